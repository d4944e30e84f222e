"""Bending method, stage 1: continue the surface past its outline so the net can land there."""

from __future__ import annotations

import math

import igl
import numpy as np
from scipy.spatial import cKDTree

from fourdmesh.errors import SurfaceError, UserError
from fourdmesh.mesh.surface import Surface
from .query import ExtendedSurface, MIN_FIT_POINTS, MeshQuery, row_dot, size_mm, unit_rows, quadric_fit


def _boundary_frames(surface: Surface, query: MeshQuery) -> tuple[np.ndarray, ...]:
    """Boundary loop with, per vertex, tangent, outward conormal, normal and mitre factor."""
    name = surface.source or "surface"
    loops = igl.boundary_loop_all(surface.faces)
    if not loops or max(len(lp) for lp in loops) < 3:
        raise SurfaceError(f"{name}: it has no boundary (a closed surface); "
                           "the bending method needs an open surface with one outline")
    if len(loops) > 1:
        raise SurfaceError(f"{name}: it has {len(loops)} boundary loops (holes or several pieces); "
                           "the bending method needs one outline: fill the holes or split the part")
    loop = np.asarray(loops[0], dtype=np.int64)
    p = surface.vertices[loop]
    n = query.vertex_normals[loop]
    edge = unit_rows(np.roll(p, -1, axis=0) - p)  # edge i runs from vertex i to i + 1
    tangent = unit_rows(edge + np.roll(edge, 1, axis=0))
    conormal = unit_rows(np.cross(tangent, n))
    edge_out = unit_rows(np.cross(edge, unit_rows(n + np.roll(n, -1, axis=0))))
    # Which side is outside: the third vertex of each boundary edge's face is inside.
    third = _boundary_third_vertices(surface.faces, loop)
    vote = row_dot(edge_out, p - surface.vertices[third]).sum()
    if vote < 0:
        conormal, edge_out = -conormal, -edge_out
    # Mitre so that the offset keeps a corner's shape; capped for very sharp tips.
    cos_half = np.clip(row_dot(conormal, edge_out), 0.5, 1.0)
    return loop, p, tangent, conormal, n, 1.0 / cos_half


def _boundary_third_vertices(faces: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """For each boundary edge (loop[i], loop[i + 1]), the third vertex of its one face."""
    a = faces.ravel()
    b = np.roll(faces, -1, axis=1).ravel()
    c = np.roll(faces, -2, axis=1).ravel()
    n = int(faces.max()) + 1
    key = np.minimum(a, b) * n + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    nxt = np.roll(loop, -1)
    want = np.minimum(loop, nxt) * n + np.maximum(loop, nxt)
    pos = np.clip(np.searchsorted(key[order], want), 0, len(key) - 1)
    found = key[order][pos] == want
    return np.where(found, c[order[pos]], loop)


def boundary_fit(surface: Surface, loop: np.ndarray, tangent: np.ndarray, conormal: np.ndarray,
                 normal: np.ndarray, radius_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit a quadratic height field h(u, v) around each boundary vertex (u along the outline,
    v outward) over ``radius_mm`` (and at least its MIN_FIT_POINTS nearest vertices: a coarse
    mesh holds few on a boundary vertex's one side). Returns the fitted conormal, normal and
    normal curvature across the outline (1/mm, + bending towards the normal)."""
    V = surface.vertices
    k = min(3 * MIN_FIT_POINTS, len(V))
    dist, idx = cKDTree(V).query(V[loop], k=k)
    w = ((dist <= radius_mm) | (np.arange(k) < MIN_FIT_POINTS)).astype(np.float64)
    coef = quadric_fit(V, V[loop], tangent, conormal, normal, idx, w)
    good = np.isfinite(coef).all(axis=1)
    coef[~good] = 0.0
    slope_u, slope_v = coef[:, 3:4], coef[:, 4:5]
    t_u = tangent + slope_u * normal
    t_v = conormal + slope_v * normal
    n_fit = unit_rows(np.cross(t_u, t_v))
    n_fit *= np.sign(row_dot(n_fit, normal))[:, None]
    c_fit = unit_rows(t_v - row_dot(t_v, n_fit)[:, None] * n_fit)
    kappa = 2.0 * coef[:, 2] / (1.0 + slope_v[:, 0] ** 2) ** 1.5
    # Light smoothing along the loop: one-sided fits are noisy at mesh scale.
    for _ in range(3):
        kappa = 0.5 * kappa + 0.25 * (np.roll(kappa, 1) + np.roll(kappa, -1))
    return c_fit, n_fit, kappa


def extend_surface(surface: Surface, distance_mm: float, *, step_mm: float | None = None,
                   fit_radius_mm: float | None = None, query: MeshQuery | None = None) -> ExtendedSurface:
    """Continue ``surface`` by about ``distance_mm`` past its outline.

    Each boundary vertex walks outward along its conormal on a circle of the surface's normal
    curvature there (so slope and curvature continue: both come from a quadratic fit over
    ``fit_radius_mm``), in rings ``step_mm`` apart; the band between rings is triangulated.
    The original vertices and faces keep their indices. Where a concave stretch of outline
    makes the front cross itself, the crossing vertices merge and folded triangles are dropped.
    ``query`` is the original surface's MeshQuery, if one exists already.
    """
    if not distance_mm > 0:
        raise UserError(f"extension distance must be positive, got {distance_mm!r} mm")
    query = query or MeshQuery(surface.vertices, surface.faces)
    loop, p, tangent, c, n, mitre = _boundary_frames(surface, query)
    edge_mm = float(np.median(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)))
    n_rings = max(1, min(40, math.ceil(distance_mm / (step_mm or edge_mm))))
    step = distance_mm / n_rings
    radius = fit_radius_mm or max(3 * edge_mm, distance_mm / 3)
    c, n, kappa = boundary_fit(surface, loop, tangent, c, n, radius_mm=radius)
    ring_pos, ring_normal = _march_rings(p, c, n, kappa, mitre, step, n_rings)
    V = np.vstack([surface.vertices, *ring_pos])
    k0 = len(surface.vertices)
    rings = [loop] + [k0 + r * len(loop) + np.arange(len(loop)) for r in range(n_rings)]
    band = _orient_like(V, _band_faces(rings), surface, loop)
    frame_n = np.zeros_like(V)
    frame_n[loop] = n
    frame_n[k0:] = np.vstack(ring_normal)
    band = _drop_folds(V, band, frame_n)
    ext = Surface(V, np.vstack([surface.faces, band]), (surface.source or "surface") + " (extended)")
    return ExtendedSurface(ext, len(surface.faces), p.copy(), float(distance_mm), query.up_sign)


def _march_rings(p, c, n, kappa, mitre, step, n_rings):
    """Walk each boundary vertex outward on its circle of curvature, one ring per step."""
    pos, c, n, kappa, mitre = p.copy(), c.copy(), n.copy(), kappa.copy(), mitre.copy()
    ref = np.roll(p, -1, axis=0) - p
    ring_pos, ring_normal = [], []
    for _ in range(n_rings):
        s = step * mitre
        half = 0.5 * kappa * s
        chord = s * np.sinc(half / np.pi)  # 2 sin(k s / 2) / k, stable at k = 0
        pos = pos + chord[:, None] * (np.cos(half)[:, None] * c + np.sin(half)[:, None] * n)
        turn = (kappa * s)[:, None]
        c, n = np.cos(turn) * c + np.sin(turn) * n, -np.sin(turn) * c + np.cos(turn) * n
        pos, c, n, kappa, mitre = _merge_crossings(pos, c, n, kappa, mitre, ref)
        ring_pos.append(pos.copy())
        ring_normal.append(n.copy())
    return ring_pos, ring_normal


def _drop_folds(V: np.ndarray, band: np.ndarray, frame_n: np.ndarray) -> np.ndarray:
    """Drop band triangles that collapsed or turned over (where a concave stretch of outline
    made the front cross itself): a fold would give the net a second sheet to land on."""
    tri = V[band]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    facing = row_dot(cross, frame_n[band].sum(axis=1))
    side = np.sign(np.median(facing))  # the winding's side, set by _orient_like
    return band[(area > 1e-12 * size_mm(V) ** 2) & (side * facing > 0.5 * 2 * area)]


def _merge_crossings(pos, c, n, kappa, mitre, ref):
    """Collapse ring neighbours whose offsets crossed (a concave corner or notch consumes that
    part of the front, as in a polygon offset); merged vertices then move as one."""
    k = len(pos)
    for _ in range(k):
        j = (np.arange(k) + 1) % k
        crossed = np.flatnonzero(row_dot(pos[j] - pos, ref) < 0)
        if len(crossed) == 0:
            break
        a, b = crossed, (crossed + 1) % k
        for arr in (pos, c, n):
            arr[a] = arr[b] = 0.5 * (arr[a] + arr[b])
        for arr in (kappa, mitre):
            arr[a] = arr[b] = 0.5 * (arr[a] + arr[b])
        c[a] = c[b] = unit_rows(c[a])
        n[a] = n[b] = unit_rows(n[a])
    return pos, c, n, kappa, mitre


def _band_faces(rings: list[np.ndarray]) -> np.ndarray:
    faces = []
    for inner, outer in zip(rings[:-1], rings[1:]):
        a, b = inner, np.roll(inner, -1)
        c, d = np.roll(outer, -1), outer
        faces.append(np.column_stack([a, b, c]))
        faces.append(np.column_stack([a, c, d]))
    return np.vstack(faces).astype(np.int64)


def _orient_like(V: np.ndarray, band: np.ndarray, surface: Surface, loop: np.ndarray) -> np.ndarray:
    """Flip the band's winding if it disagrees with the original faces along the outline."""
    first = band[: 2 * len(loop)]  # the faces touching the outline, first vertex on it
    tri = V[first]
    band_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.nan_to_num(igl.per_vertex_normals(surface.vertices, surface.faces))
    agree = row_dot(band_n, vn[first[:, 0]]).sum()
    return band if agree >= 0 else band[:, [0, 2, 1]]
