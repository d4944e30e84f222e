"""Bending method, stage 2: the Chebyshev net by the compass method from two geodesic seeds."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from fourdmesh.errors import UserError
from fourdmesh.mesh.surface import Surface
from .query import MAX_GRID_NODES, MeshQuery, ON_SURFACE_REL_TOL, row_dot, unit_rows
from .stats import NetStats


def circle_surface_root(query: MeshQuery, centre: np.ndarray, radius: np.ndarray, e1: np.ndarray,
                        e2: np.ndarray, *, tol_mm: float, max_iter: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Where the circle ``centre + radius (cos phi e1 + sin phi e2)`` meets the surface, the
    crossing nearest ``phi = 0``; vectorised over rows.

    Each iteration takes the face nearest the current point and solves the circle against
    that face's plane in closed form (a cos phi + b sin phi = c), so a root inside a face is
    exact. Returns (points, ok); ok is False where no crossing with |phi| < pi/2 exists on
    the mesh (the circle misses the surface or the crossing lies beyond its edge).
    """
    m = len(centre)
    phi = np.zeros(m)
    out = np.full((m, 3), np.nan)
    ok = np.zeros(m, dtype=bool)
    active = np.arange(m)
    for _ in range(max_iter):
        if len(active) == 0:
            break
        ph = phi[active]
        X = centre[active] + radius[active, None] * (np.cos(ph)[:, None] * e1[active]
                                                     + np.sin(ph)[:, None] * e2[active])
        d, face, cp = query.closest(X)
        landed = d < tol_mm
        hit = landed & (np.abs(ph) < 0.5 * np.pi)  # beyond pi/2 is the back side: the node behind
        out[active[hit]] = X[hit]
        ok[active[hit]] = True
        keep = ~landed
        active, face, cp, ph = active[keep], face[keep], cp[keep], ph[keep]
        nf = query.face_normals[face]
        a = radius[active] * row_dot(nf, e1[active])
        b = radius[active] * row_dot(nf, e2[active])
        c0 = row_dot(nf, centre[active] - cp)
        rho = np.hypot(a, b)
        beta = np.arctan2(b, a)
        with np.errstate(invalid="ignore", divide="ignore"):
            delta = np.arccos(np.clip(-c0 / rho, -1.0, 1.0))
        r1 = _wrap(beta + delta)
        r2 = _wrap(beta - delta)
        new = np.where(np.abs(r1) <= np.abs(r2), r1, r2)
        # The same angle again without landing: either the crossing lies past the mesh's edge,
        # or the point sits over a ridge whose edge the AABB attributed to the face it left.
        # A Newton step on the smooth signed distance tells them apart: it moves only off a ridge.
        again = np.isfinite(new) & (np.abs(new - ph) < 1e-14)
        if again.any():
            new[again] = _smooth_newton(query, centre[active[again]], radius[active[again]],
                                        e1[active[again]], e2[active[again]], ph[again], face[again], cp[again])
        stuck = ~np.isfinite(new) | (rho < 1e-12) | (np.abs(new - ph) < 1e-14)
        phi[active] = np.where(stuck, ph, new)
        active = active[~stuck]
    return out, ok


def _smooth_newton(query: MeshQuery, centre, radius, e1, e2, phi, face, cp) -> np.ndarray:
    """One Newton step on phi for the signed distance along the interpolated normal at cp."""
    x = centre + radius[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    dx = radius[:, None] * (-np.sin(phi)[:, None] * e1 + np.cos(phi)[:, None] * e2)
    n = query.normals_at(cp, face)
    f = row_dot(x - cp, n)
    slope = row_dot(dx, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        step = np.where(np.abs(slope) > 1e-12 * radius, -f / slope, 0.0)
    return phi + np.clip(step, -0.25, 0.25)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def net_frame(surface: Surface, query: MeshQuery | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre point (the surface point nearest the area centroid) and two orthogonal unit
    tangent directions there: the footprint's principal axis, or the x axis when the
    footprint has no clear long side (a square), so square parts get axis-aligned nets."""
    query = query or MeshQuery(surface.vertices, surface.faces)
    tri = surface.vertices[surface.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    centroid = (tri.mean(axis=1) * area[:, None]).sum(axis=0) / max(area.sum(), 1e-300)
    cp, face, normal, _ = query.project(centroid[None])
    centre, nrm = cp[0], normal[0]
    rel = surface.vertices - centre
    flat = rel - np.outer(rel @ nrm, nrm)
    w, vec = np.linalg.eigh(flat.T @ flat)
    major = vec[:, 2]
    if w[2] < 1.1 * w[1]:
        axis = np.array([1.0, 0.0, 0.0]) if abs(nrm[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        major = axis
    d1 = unit_rows(major - (major @ nrm) * nrm)
    if d1[np.argmax(np.abs(d1))] < 0:  # deterministic sign
        d1 = -d1
    d2 = np.cross(nrm, d1)
    return centre, d1, d2


@dataclass
class ChebyshevNet:
    """A quad net of equal edges grown on a surface (NaN rows where no node could land)."""

    points: np.ndarray  # (n_i, n_j, 3) mm, NaN where there is no node
    centre_index: tuple[int, int]
    spacing_mm: float
    directions: np.ndarray  # (2, 3) seed tangent directions at the centre
    stats: NetStats

    @property
    def placed(self) -> np.ndarray:
        return np.isfinite(self.points[..., 0])

    @property
    def nodes(self) -> np.ndarray:
        return self.points.reshape(-1, 3)

    @property
    def edges(self) -> np.ndarray:
        """(m, 2) flat node ids of every edge with both ends placed (i-edges, then j-edges)."""
        return np.vstack(grid_edges(self.placed))

    @property
    def seed_angle_rad(self) -> float:
        d1, d2 = self.directions
        return float(np.arctan2(np.linalg.norm(np.cross(d1, d2)), d1 @ d2))


def grid_edges(placed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat node ids (i * n_j + j) of the i-edges and of the j-edges with both ends placed."""
    n_i, n_j = placed.shape
    ids = np.arange(n_i * n_j).reshape(n_i, n_j)
    ei = np.column_stack([ids[:-1, :][placed[:-1] & placed[1:]], ids[1:, :][placed[:-1] & placed[1:]]])
    pj = placed[:, :-1] & placed[:, 1:]
    ej = np.column_stack([ids[:, :-1][pj], ids[:, 1:][pj]])
    return ei.reshape(-1, 2), ej.reshape(-1, 2)


def seed_curves(query: MeshQuery, centre: np.ndarray, directions: np.ndarray, spacing_mm: float,
                n_steps: int, *, tol_mm: float) -> np.ndarray:
    """Discrete geodesics from ``centre``, one per row of ``directions``: each step is the
    surface point at ``spacing_mm`` from the last, in the plane of the walking direction and
    the surface normal (the straightest continuation). (k, n_steps + 1, 3), NaN past the end."""
    k = len(directions)
    out = np.full((k, n_steps + 1, 3), np.nan)
    out[:, 0] = centre
    heading = np.asarray(directions, dtype=np.float64)
    alive = np.arange(k)
    for step in range(1, n_steps + 1):
        p = out[alive, step - 1]
        _, _, nrm, _ = query.project(p)
        t = unit_rows(heading[alive] - row_dot(heading[alive], nrm)[:, None] * nrm)
        radius = np.full(len(alive), spacing_mm)
        x, ok = circle_surface_root(query, p, radius, t, nrm, tol_mm=tol_mm)
        alive = alive[ok]
        out[alive, step] = x[ok]
        heading[alive] = unit_rows(x[ok] - p[ok])
        if len(alive) == 0:
            break
    return out


def anti_diagonal(k: int, ci: int, cj: int, n_i: int, n_j: int) -> tuple[np.ndarray, ...]:
    """Grid indices of the nodes at L1 distance k from the centre off the seed axes, with
    their neighbours nearer the centre: X, A (one step back in i), B (in j), D (both)."""
    parts = []
    for si in (1, -1):
        for sj in (1, -1):
            a = np.arange(1, k)
            i, j = ci + si * a, cj + sj * (k - a)
            ok = (i >= 0) & (i < n_i) & (j >= 0) & (j < n_j)
            i, j = i[ok], j[ok]
            parts.append(np.column_stack([i, j, i - si, j, i, j - sj, i - si, j - sj]))
    allp = np.vstack(parts) if parts else np.zeros((0, 8), dtype=np.int64)
    return tuple(allp.T)


def chebyshev_net(ext_surface, spacing_mm: float, centre: np.ndarray, directions, *,
                  query: MeshQuery | None = None, max_steps: int | None = None) -> ChebyshevNet:
    """Grow the Chebyshev net of edge ``spacing_mm`` on ``ext_surface`` from ``centre``.

    ``directions`` is (d1, d2): tangent directions of the two seed curves at ``centre``.
    Node (i, j) off the seeds is the surface point at ``spacing_mm`` from both (i -+ 1, j)
    and (i, j -+ 1): the circle where the two spheres meet crosses the surface twice, at the
    opposite diagonal neighbour and at the new node; the root solver starts on the far side.
    All nodes of one anti-diagonal (all four quadrants) are solved as one batch.
    """
    query = query or MeshQuery.of(ext_surface)
    spacing = float(spacing_mm)
    tol = ON_SURFACE_REL_TOL * query.size_mm
    # Start on the surface, with the seed directions in its tangent plane there, so the flat
    # seeds meet at the angle the 3D seeds do.
    cp, _, nrm, _ = query.project(np.asarray(centre, dtype=np.float64).reshape(1, 3))
    centre, nrm = cp[0], nrm[0]
    d1, d2 = (unit_rows(np.asarray(d, dtype=np.float64) - (np.asarray(d, dtype=np.float64) @ nrm) * nrm)
              for d in directions)
    if not (np.linalg.norm(d1) > 0 and np.linalg.norm(d2) > 0 and np.linalg.norm(np.cross(d1, d2)) > 1e-6):
        raise UserError("the two seed directions must be distinct and not along the surface normal")
    if max_steps is None:
        max_steps = int(math.ceil(1.6 * _reach_mm(query.V, centre) / spacing)) + 2
    n = 2 * max_steps + 1
    if n * n > MAX_GRID_NODES:
        raise UserError(f"net spacing {spacing:g} mm is too small for a surface of {query.size_mm:.0f} mm "
                        f"(about {n * n} net nodes); use a larger net spacing")
    t0 = time.perf_counter()
    seeds = seed_curves(query, centre, np.array([d1, -d1, d2, -d2]), spacing, max_steps, tol_mm=tol)
    pts = np.full((n, n, 3), np.nan)
    c = max_steps
    pts[c:, c], pts[c::-1, c], pts[c, c:], pts[c, c::-1] = seeds
    t_seed = time.perf_counter() - t0
    placed_interior = _grow_quadrants(query, pts, c, spacing, tol)
    # The centre starts all four seeds: count it once.
    stats = NetStats(seed_nodes=int(np.isfinite(seeds[..., 0]).sum() - 3), interior_nodes=placed_interior,
                     grid_shape=(n, n), seed_time_s=t_seed, grow_time_s=time.perf_counter() - t0 - t_seed,
                     nodes=int(np.isfinite(pts[..., 0]).sum()), min_net_angle_deg=_min_quad_angle_deg(pts))
    return ChebyshevNet(pts, (c, c), spacing, np.array([d1, d2]), stats)


def _min_quad_angle_deg(pts: np.ndarray) -> float:
    """Smallest corner angle of the net's quads: how far the net had to shear to fit."""
    a, b, d = pts[:-1, :-1], pts[1:, :-1], pts[:-1, 1:]
    u, v = b - a, d - a
    with np.errstate(invalid="ignore"):
        ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), row_dot(u, v)))
    ang = ang[np.isfinite(ang)]
    return float(np.minimum(ang, 180.0 - ang).min()) if len(ang) else float("nan")


def _reach_mm(vertices: np.ndarray, centre: np.ndarray) -> float:
    return float(np.linalg.norm(vertices - centre, axis=1).max())


def _grow_quadrants(query: MeshQuery, pts: np.ndarray, c: int, spacing: float, tol: float) -> int:
    n_i, n_j = pts.shape[:2]
    total = 0
    for k in range(2, n_i + n_j):
        I, J, IA, JA, IB, JB, ID, JD = anti_diagonal(k, c, c, n_i, n_j)
        A, B, D = pts[IA, JA], pts[IB, JB], pts[ID, JD]
        ready = np.isfinite(A[:, 0]) & np.isfinite(B[:, 0]) & np.isfinite(D[:, 0])
        if not ready.any():
            break
        I, J, A, B, D = I[ready], J[ready], A[ready], B[ready], D[ready]
        x, ok = compass_step(query, A, B, D, spacing, tol_mm=tol)
        pts[I[ok], J[ok]] = x[ok]
        total += int(ok.sum())
    return total


def compass_step(query: MeshQuery, A: np.ndarray, B: np.ndarray, D: np.ndarray, spacing_mm: float,
                 *, tol_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Surface points at ``spacing_mm`` from both A and B, on the side of AB away from D."""
    ab = B - A
    dist = np.linalg.norm(ab, axis=1)
    u = unit_rows(ab)
    mid = 0.5 * (A + B)
    with np.errstate(invalid="ignore"):
        r = np.sqrt(spacing_mm**2 - 0.25 * dist**2)
    away = mid - D
    away = away - row_dot(away, u)[:, None] * u
    e1 = unit_rows(away)
    e2 = np.cross(u, e1)
    good = np.isfinite(r) & (np.linalg.norm(away, axis=1) > 1e-9 * spacing_mm) & (dist > 0)
    x = np.full_like(A, np.nan)
    ok = np.zeros(len(A), dtype=bool)
    if good.any():
        xg, okg = circle_surface_root(query, mid[good], r[good], e1[good], e2[good], tol_mm=tol_mm)
        x[good], ok[good] = xg, okg
    return x, ok
