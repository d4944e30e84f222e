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

:func:`flatten_bending` runs them and returns a :class:`~fourdmesh.pattern.FlatMesh`.

Net indexing: grid node ``(i, j)`` lives at ``points[i, j]``; the centre is ``centre_index``.
An "i-edge" joins ``(i, j)`` and ``(i + 1, j)``, a "j-edge" ``(i, j)`` and ``(i, j + 1)``.
Every node off the seed curves is placed from its two neighbours nearer the centre, so
every edge is a constructing edge of exactly one node: its end farther from the centre.
"""

from __future__ import annotations

import math
import numbers
import time
from dataclasses import dataclass, field

import igl
import numpy as np
from scipy.spatial import cKDTree

from fourdmesh.defaults import MAX_BENDING_CURVATURE_PER_MM
from fourdmesh.errors import SurfaceError, UserError
from fourdmesh.pattern import FlatMesh
from fourdmesh.surface import Surface

# Grids larger than this are a mistake (a spacing far too small for the part), not a design.
MAX_GRID_NODES = 4_000_000
# A node counts as on the surface when the closest-point distance is below this times the
# surface size; the root solver lands on a face plane exactly, so this is only a guard.
ON_SURFACE_REL_TOL = 1e-9
# Edges bending less than this count as straight in the figures (a mesh measures no finer);
# the bend angles themselves are passed on as measured.
STRAIGHT_RAD = 1e-4
# Vertices in the quadratic fit at each boundary vertex (extension), at least.
MIN_FIT_POINTS = 20
# Nearest vertices in the quadric fit behind each vertex normal.
FIT_NEIGHBOURS = 16


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, v / n, 0.0)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", a, b)


def _size_mm(vertices: np.ndarray) -> float:
    return float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))


# --------------------------------------------------------------------------------------
# Closest points, normals and rays on a mesh
# --------------------------------------------------------------------------------------


def quadric_fit(vertices: np.ndarray, origin: np.ndarray, t1: np.ndarray, t2: np.ndarray, normal: np.ndarray,
                idx: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Weighted least-squares height fields h = a u^2 + b uv + c v^2 + d u + e v + g, one per
    row: (u, v, h) are the coordinates of ``vertices[idx[r]]`` in the frame (t1, t2, normal)
    at ``origin[r]``. Returns (m, 6) coefficients (a, b, c, d, e, g); NaN rows where singular."""
    d = vertices[idx] - origin[:, None, :]
    u, v, h = _dot(d, t1[:, None]), _dot(d, t2[:, None]), _dot(d, normal[:, None])
    A = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=-1)
    Aw = A * weight[..., None]
    AtA = np.einsum("nki,nkj->nij", Aw, A, optimize=True)
    Atb = np.einsum("nki,nk->ni", Aw, h, optimize=True)
    scale = np.einsum("nii->n", AtA)[:, None, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.linalg.solve(AtA + 1e-12 * scale * np.eye(6), Atb[..., None])[..., 0]


def fitted_vertex_frames(vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray | None = None,
                         k: int = FIT_NEIGHBOURS) -> tuple[np.ndarray, np.ndarray]:
    """Vertex normals and largest |principal curvature| (1/mm) from a quadratic height field
    fitted to each vertex's k nearest vertices.

    Angle-weighted face normals are off by a degree or two on irregular CAD triangulations,
    which is the whole bending signal of a 10 mm edge on a gentle surface; a quadric fit is
    exact to second order. Where a fit is degenerate or disagrees wildly with the face-based
    normal (a crease, a sliver neighbourhood) the face-based normal is kept and the
    curvature is NaN.
    """
    curvature = np.full(len(vertices), np.nan)
    used = np.unique(faces) if faces is not None else np.arange(len(vertices))
    if len(used) < 6:
        return normals, curvature
    P, N = vertices[used], normals[used]  # vertices no face uses must not bend the fits
    dist, idx = cKDTree(P).query(P, k=min(k, len(P)))
    helper = np.where(np.abs(N[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    t1 = _unit(np.cross(N, helper))
    t2 = np.cross(N, t1)
    w = 1.0 / (1.0 + (dist / (dist[:, -1:] + 1e-300)) ** 2)  # nearer vertices count more
    coef = quadric_fit(P, P, t1, t2, N, idx, w)
    fitted = _unit(N - coef[:, 3:4] * t1 - coef[:, 4:5] * t2)
    ok = np.isfinite(fitted).all(axis=1) & (_dot(fitted, N) > math.cos(math.radians(30)))
    out = normals.copy()
    out[used] = np.where(ok[:, None], fitted, N)
    # Principal curvatures: eigenvalues of the Hessian [[2a, b], [b, 2c]] over the metric
    # factor (1 + |grad h|^2); exact at the origin to first order in the slope.
    a, b, c = coef[:, 0], coef[:, 1], coef[:, 2]
    mean = a + c
    half_gap = np.sqrt((a - c) ** 2 + b**2)
    slope2 = coef[:, 3] ** 2 + coef[:, 4] ** 2
    k_abs = (np.abs(mean) + half_gap) / (1.0 + slope2) ** 1.5
    curvature[used] = np.where(ok, k_abs, np.nan)
    return out, curvature


class MeshQuery:
    """Closest-point queries, oriented normals and ray casts on one triangle mesh (igl AABB).

    Normals are oriented so that the surface's "up" (area-weighted mean normal) has z >= 0;
    the bending sign convention (+ convex seen from above) is relative to that side. Vertex
    normals (and curvatures) come from local quadric fits (:func:`fitted_vertex_frames`) unless
    ``fit_normals`` is False. ``up_sign`` (+1 / -1 on the winding's normals) fixes "up"
    explicitly, so that an extended surface keeps the side its original chose.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, fit_normals: bool = True,
                 up_sign: float | None = None):
        self.V = np.ascontiguousarray(vertices, dtype=np.float64)
        self.F = np.ascontiguousarray(faces, dtype=np.int64)
        self.tree = igl.AABB()
        self.tree.init(self.V, self.F)
        tri = self.V[self.F]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if up_sign is None:
            up_sign = -1.0 if cross.sum(axis=0)[2] < 0 else 1.0
        self.up_sign = float(up_sign)
        self.face_normals = self.up_sign * _unit(cross)
        vn = self.up_sign * np.nan_to_num(igl.per_vertex_normals(self.V, self.F))
        self.vertex_curvature = np.full(len(self.V), np.nan)  # max |principal curvature|, 1/mm
        if fit_normals:
            vn, self.vertex_curvature = fitted_vertex_frames(self.V, vn, self.F)
        self.vertex_normals = vn
        self.size_mm = _size_mm(self.V)

    @classmethod
    def of(cls, surface) -> "MeshQuery":
        """A query for a Surface (or ExtendedSurface), passing an existing query through."""
        if isinstance(surface, MeshQuery):
            return surface
        if isinstance(surface, ExtendedSurface):
            return cls(surface.surface.vertices, surface.surface.faces, up_sign=surface.up_sign)
        return cls(surface.vertices, surface.faces)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, face index, closest point) for each point."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        sq, face, cp = self.tree.squared_distance(self.V, self.F, pts)
        return np.sqrt(np.maximum(sq, 0.0)), face, cp

    def normals_at(self, points_on_faces: np.ndarray, face: np.ndarray) -> np.ndarray:
        """Smooth normals: vertex normals interpolated barycentrically over ``face``."""
        tri = self.V[self.F[face]]
        w = igl.barycentric_coordinates(
            np.ascontiguousarray(points_on_faces), np.ascontiguousarray(tri[:, 0]),
            np.ascontiguousarray(tri[:, 1]), np.ascontiguousarray(tri[:, 2]))
        n = np.einsum("pk,pkd->pd", w, self.vertex_normals[self.F[face]])
        n = _unit(n)
        bad = np.linalg.norm(n, axis=1) < 0.5
        n[bad] = self.face_normals[face[bad]]
        return n

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(closest point, face, smooth normal there, distance) for each point."""
        d, face, cp = self.closest(points)
        return cp, face, self.normals_at(cp, face), d

    def smooth_points(self, points_on_faces: np.ndarray, face: np.ndarray) -> np.ndarray:
        """Lift points on the facets towards the smooth surface the mesh samples.

        Phong tessellation with shape factor 1/2: ``p - 1/2 sum_i w_i ((p - v_i) . n_i) n_i``
        cancels the flat-facet error to second order (exact for a quadric's height field), so
        short edges do not pick up the facets' kinks as bending.
        """
        tri = self.V[self.F[face]]
        w = igl.barycentric_coordinates(
            np.ascontiguousarray(points_on_faces), np.ascontiguousarray(tri[:, 0]),
            np.ascontiguousarray(tri[:, 1]), np.ascontiguousarray(tri[:, 2]))
        vn = self.vertex_normals[self.F[face]]
        off = _dot(points_on_faces[:, None, :] - tri, vn)  # (p, 3)
        return points_on_faces - 0.5 * np.einsum("pk,pk,pkd->pd", w, off, vn)

    def ray_nearest(self, origins: np.ndarray, directions: np.ndarray,
                    reach_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The hit nearest each origin on the line origin + t * direction, |t| < reach_mm.

        Rays start ``reach_mm`` before and after the origin (a ray starting on the surface
        can miss it). Returns (points, hit mask); points are NaN where the line misses.
        """
        o = np.ascontiguousarray(origins, dtype=np.float64)
        d = np.ascontiguousarray(_unit(directions), dtype=np.float64)
        h = np.asarray(reach_mm, dtype=np.float64)[:, None]
        fa, ta, _ = self.tree.intersect_ray_first(self.V, self.F, np.ascontiguousarray(o - h * d), d)
        fb, tb, _ = self.tree.intersect_ray_first(self.V, self.F, np.ascontiguousarray(o + h * d),
                                                  np.ascontiguousarray(-d))
        sa = np.where(fa >= 0, ta - h[:, 0], np.inf)  # signed offsets from the origin
        sb = np.where(fb >= 0, h[:, 0] - tb, np.inf)
        t = np.where(np.abs(sa) <= np.abs(sb), sa, sb)
        hit = np.isfinite(t) & (np.abs(t) <= h[:, 0])
        pts = np.full_like(o, np.nan)
        pts[hit] = o[hit] + t[hit, None] * d[hit]
        return pts, hit


# --------------------------------------------------------------------------------------
# Stage 1: extend the surface beyond its outline
# --------------------------------------------------------------------------------------


@dataclass
class ExtendedSurface:
    """The surface continued past its outline; the original faces come first, unchanged."""

    surface: Surface
    n_original_faces: int
    outline: np.ndarray  # (k, 3) the original boundary loop (closed: last joins first)
    distance_mm: float
    up_sign: float = 1.0  # the original's "up" on its winding normals (see MeshQuery)

    def is_original_face(self, face: np.ndarray) -> np.ndarray:
        return np.asarray(face) < self.n_original_faces

    @property
    def outline_segments(self) -> np.ndarray:
        k = len(self.outline)
        return np.column_stack([np.arange(k), (np.arange(k) + 1) % k]).astype(np.int64)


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
    edge = _unit(np.roll(p, -1, axis=0) - p)  # edge i runs from vertex i to i + 1
    tangent = _unit(edge + np.roll(edge, 1, axis=0))
    conormal = _unit(np.cross(tangent, n))
    edge_out = _unit(np.cross(edge, _unit(n + np.roll(n, -1, axis=0))))
    # Which side is outside: the third vertex of each boundary edge's face is inside.
    third = _boundary_third_vertices(surface.faces, loop)
    vote = _dot(edge_out, p - surface.vertices[third]).sum()
    if vote < 0:
        conormal, edge_out = -conormal, -edge_out
    # Mitre so that the offset keeps a corner's shape; capped for very sharp tips.
    cos_half = np.clip(_dot(conormal, edge_out), 0.5, 1.0)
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
    n_fit = _unit(np.cross(t_u, t_v))
    n_fit *= np.sign(_dot(n_fit, normal))[:, None]
    c_fit = _unit(t_v - _dot(t_v, n_fit)[:, None] * n_fit)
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
    facing = _dot(cross, frame_n[band].sum(axis=1))
    side = np.sign(np.median(facing))  # the winding's side, set by _orient_like
    return band[(area > 1e-12 * _size_mm(V) ** 2) & (side * facing > 0.5 * 2 * area)]


def _merge_crossings(pos, c, n, kappa, mitre, ref):
    """Collapse ring neighbours whose offsets crossed (a concave corner or notch consumes that
    part of the front, as in a polygon offset); merged vertices then move as one."""
    k = len(pos)
    for _ in range(k):
        j = (np.arange(k) + 1) % k
        crossed = np.flatnonzero(_dot(pos[j] - pos, ref) < 0)
        if len(crossed) == 0:
            break
        a, b = crossed, (crossed + 1) % k
        for arr in (pos, c, n):
            arr[a] = arr[b] = 0.5 * (arr[a] + arr[b])
        for arr in (kappa, mitre):
            arr[a] = arr[b] = 0.5 * (arr[a] + arr[b])
        c[a] = c[b] = _unit(c[a])
        n[a] = n[b] = _unit(n[a])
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
    agree = _dot(band_n, vn[first[:, 0]]).sum()
    return band if agree >= 0 else band[:, [0, 2, 1]]


# --------------------------------------------------------------------------------------
# Stage 2: the Chebyshev net by the compass method
# --------------------------------------------------------------------------------------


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
        a = radius[active] * _dot(nf, e1[active])
        b = radius[active] * _dot(nf, e2[active])
        c0 = _dot(nf, centre[active] - cp)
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
    f = _dot(x - cp, n)
    slope = _dot(dx, n)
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
    d1 = _unit(major - (major @ nrm) * nrm)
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
    info: dict = field(default_factory=dict)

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
        t = _unit(heading[alive] - _dot(heading[alive], nrm)[:, None] * nrm)
        radius = np.full(len(alive), spacing_mm)
        x, ok = circle_surface_root(query, p, radius, t, nrm, tol_mm=tol_mm)
        alive = alive[ok]
        out[alive, step] = x[ok]
        heading[alive] = _unit(x[ok] - p[ok])
        if len(alive) == 0:
            break
    return out


def _diagonal(k: int, ci: int, cj: int, n_i: int, n_j: int) -> tuple[np.ndarray, ...]:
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
    d1, d2 = (_unit(np.asarray(d, dtype=np.float64) - (np.asarray(d, dtype=np.float64) @ nrm) * nrm)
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
    info = {"seed_nodes": int(np.isfinite(seeds[..., 0]).sum() - 3), "interior_nodes": placed_interior,
            "grid_shape": (n, n), "seed_time_s": t_seed, "grow_time_s": time.perf_counter() - t0 - t_seed}
    info["nodes"] = int(np.isfinite(pts[..., 0]).sum())
    info["min_net_angle_deg"] = _min_quad_angle_deg(pts)
    return ChebyshevNet(pts, (c, c), spacing, np.array([d1, d2]), info)


def _min_quad_angle_deg(pts: np.ndarray) -> float:
    """Smallest corner angle of the net's quads: how far the net had to shear to fit."""
    a, b, d = pts[:-1, :-1], pts[1:, :-1], pts[:-1, 1:]
    u, v = b - a, d - a
    with np.errstate(invalid="ignore"):
        ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), _dot(u, v)))
    ang = ang[np.isfinite(ang)]
    return float(np.minimum(ang, 180.0 - ang).min()) if len(ang) else float("nan")


def _reach_mm(vertices: np.ndarray, centre: np.ndarray) -> float:
    return float(np.linalg.norm(vertices - centre, axis=1).max())


def _grow_quadrants(query: MeshQuery, pts: np.ndarray, c: int, spacing: float, tol: float) -> int:
    n_i, n_j = pts.shape[:2]
    total = 0
    for k in range(2, n_i + n_j):
        I, J, IA, JA, IB, JB, ID, JD = _diagonal(k, c, c, n_i, n_j)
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
    u = _unit(ab)
    mid = 0.5 * (A + B)
    with np.errstate(invalid="ignore"):
        r = np.sqrt(spacing_mm**2 - 0.25 * dist**2)
    away = mid - D
    away = away - _dot(away, u)[:, None] * u
    e1 = _unit(away)
    e2 = np.cross(u, e1)
    good = np.isfinite(r) & (np.linalg.norm(away, axis=1) > 1e-9 * spacing_mm) & (dist > 0)
    x = np.full_like(A, np.nan)
    ok = np.zeros(len(A), dtype=bool)
    if good.any():
        xg, okg = circle_surface_root(query, mid[good], r[good], e1[good], e2[good], tol_mm=tol_mm)
        x[good], ok[good] = xg, okg
    return x, ok


# --------------------------------------------------------------------------------------
# Stage 3: trim the net to the outline
# --------------------------------------------------------------------------------------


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
    info: dict = field(default_factory=dict)

    @property
    def cut(self) -> np.ndarray:
        """(m,) True for the edges that were shortened to end on the outline."""
        return self.grid_id[self.edges[:, 1]] < 0


def inside_outline(ext: ExtendedSurface, query: MeshQuery, points: np.ndarray) -> np.ndarray:
    """True where a point on the extended surface lies on the original surface (outline included)."""
    _, face, _ = query.closest(points)
    on_line = _outline_distance(ext, points)[0] <= ON_SURFACE_REL_TOL * 100 * query.size_mm
    return ext.is_original_face(face) | on_line


def _outline_distance(ext: ExtendedSurface, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    return _outline_distance(ext, q)[1]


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
    on_outline[:n_kept] = _outline_distance(ext, nodes[:n_kept])[0] <= 1e-7 * query.size_mm
    info = {"kept_edges": len(keep), "trimmed_edges": len(cross), "deleted_edges": int((n_in == 0).sum()),
            "stub_edges": int(stub.sum()), "open_edges": _open_edges(net.placed, inside.reshape(net.placed.shape)),
            "inside_nodes": int(inside.sum())}
    faces = _full_quads(net.placed.shape, inside, new_of)
    return TrimmedNet(nodes, np.vstack([e_keep, e_cross]).astype(np.int64), faces, grid_id,
                      np.vstack([keep, cross]).astype(np.int64), on_outline,
                      np.concatenate([keep_at, cross_at]).astype(np.int64), info)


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


# --------------------------------------------------------------------------------------
# Stage 4: edges to arcs
# --------------------------------------------------------------------------------------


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
    axis = _unit(na + nb)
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
    gamma = np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), _dot(u, v))
    theta = 2.0 * (np.pi - gamma)
    length = chord / np.sinc(theta / (2 * np.pi))  # R theta with chord = 2 R sin(theta / 2)
    sign = np.sign(_dot(sp - 0.5 * (sa + sb), axis))  # midpoint above the chord: centre below, convex
    return EdgeArcs(length, sign * theta, chord, sp, hit)


# --------------------------------------------------------------------------------------
# Stage 5: the net on the plane with each edge's own length
# --------------------------------------------------------------------------------------


def flat_net(length_i: np.ndarray, length_j: np.ndarray, centre_index: tuple[int, int],
             seed_angle_rad: float = 0.5 * np.pi) -> tuple[np.ndarray, np.ndarray]:
    """Lay the net out on the plane by the compass method with variable edge lengths.

    ``length_i[i, j]`` is the length of the i-edge (i, j)-(i+1, j), ``length_j[i, j]`` of the
    j-edge (i, j)-(i, j+1), NaN where there is no edge. The seeds become straight lines (a
    geodesic's beams bend only out of the plane) at ``seed_angle_rad`` to each other; node
    (i, j) is where circles of its two inner edges' lengths around its two inner
    neighbours meet, on the side away from the diagonal neighbour.
    Returns (xy (n_i, n_j, 2) NaN where unplaced, placed mask).
    """
    n_i, n_j = length_i.shape[0] + 1, length_j.shape[1] + 1
    ci, cj = centre_index
    xy = np.full((n_i, n_j, 2), np.nan)
    xy[ci, cj] = 0.0
    dir_i = np.array([1.0, 0.0])
    dir_j = np.array([math.cos(seed_angle_rad), math.sin(seed_angle_rad)])
    _seed_line(xy[ci:, cj], length_i[ci:, cj], dir_i)
    _seed_line(xy[ci::-1, cj], length_i[ci - 1::-1, cj] if ci > 0 else length_i[:0, cj], -dir_i)
    _seed_line(xy[ci, cj:], length_j[ci, cj:], dir_j)
    _seed_line(xy[ci, cj::-1], length_j[ci, cj - 1::-1] if cj > 0 else length_j[ci, :0], -dir_j)
    for k in range(2, n_i + n_j):
        I, J, IA, JA, IB, JB, ID, JD = _diagonal(k, ci, cj, n_i, n_j)
        la = length_i[np.minimum(I, IA), J]
        lb = length_j[I, np.minimum(J, JB)]
        x, ok = circle_circle(xy[IA, JA], xy[IB, JB], la, lb, xy[ID, JD])
        if not np.isfinite(xy[IA, JA, 0]).any():
            break
        xy[I[ok], J[ok]] = x[ok]
    return xy, np.isfinite(xy[..., 0])


def _seed_line(out: np.ndarray, lengths: np.ndarray, direction: np.ndarray) -> None:
    """Fill ``out[1:]`` along ``direction`` from ``out[0]`` by the cumulative lengths (in place)."""
    run = np.cumsum(lengths[: len(out) - 1])
    out[1: 1 + len(run)] = out[0] + run[:, None] * direction


def circle_circle(A: np.ndarray, B: np.ndarray, ra: np.ndarray, rb: np.ndarray,
                  D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intersections of circles (A, ra) and (B, rb) on the side of line AB away from D.
    ok is False where the circles do not meet (or an input is missing)."""
    ab = B - A
    d = np.hypot(ab[:, 0], ab[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        u = ab / d[:, None]
        x = (ra**2 - rb**2 + d**2) / (2 * d)
        h = np.sqrt(ra**2 - x**2)
    perp = np.column_stack([-u[:, 1], u[:, 0]])
    side_d = _dot(D - A, perp)
    sign = np.where(side_d > 0, -1.0, 1.0)
    p = A + x[:, None] * u + (sign * h)[:, None] * perp
    ok = np.isfinite(p).all(axis=1) & (d > 0)
    return p, ok


def grid_lengths(shape: tuple[int, int], edges: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scatter per-edge lengths (edges as flat grid ids) into the (length_i, length_j) arrays."""
    n_i, n_j = shape
    li = np.full((n_i - 1, n_j), np.nan)
    lj = np.full((n_i, n_j - 1), np.nan)
    a, b = np.minimum(edges[:, 0], edges[:, 1]), np.maximum(edges[:, 0], edges[:, 1])
    is_i = (b - a) == n_j
    li[a[is_i] // n_j, a[is_i] % n_j] = length[is_i]
    lj[a[~is_i] // n_j, a[~is_i] % n_j] = length[~is_i]
    return li, lj


# --------------------------------------------------------------------------------------
# The whole bending-method flattening
# --------------------------------------------------------------------------------------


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
    (lost: the mitred ends at two 90-degree crossings, fourdmesh.joints), so
    s >= lost / (1 - k / theta) -- with a tenth to spare for the cut beams at the outline, and
    never under two beam widths (the holes of the net at least a beam wide).
    """
    from ..actuate import passive_end_mm
    from ..joints import joint_core_mm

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
    ``info`` holds the stage figures (node and edge counts, trimmed / unplaced, curvature
    against the bending method's limit, timings).
    """
    _check_inputs(surface, spacing_mm, extension_cells)
    timings = {}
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
    flat = _assemble(surface, trimmed, arcs, xy, net, spacing_mm, ext)
    flat.info["max_principal_curvature_per_mm"] = max_principal_curvature_per_mm(
        query, np.arange(len(surface.vertices)))
    # The limit is the printer + material's (profile); the paper measured 0.022/mm.
    flat.info["curvature_limit_per_mm"] = curvature_limit_per_mm
    flat.info["exceeds_curvature_limit"] = bool(
        flat.info["max_arc_curvature_per_mm"] > curvature_limit_per_mm
        or flat.info["max_principal_curvature_per_mm"] > curvature_limit_per_mm)
    flat.info["notes"] = _notes(flat.info)
    flat.info["timings_s"] = timings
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
    xy[trimmed.edges[moved, 1]] = inner + arc_length[moved, None] * _unit(outer_grid - inner)
    return xy


def _assemble(surface: Surface, trimmed: TrimmedNet, arcs: EdgeArcs, xy: np.ndarray, net: ChebyshevNet,
              spacing_mm: float, ext: ExtendedSurface) -> FlatMesh:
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
    arc_k = arcs.curvature_per_mm[ok_edge]
    straight = np.abs(theta) < STRAIGHT_RAD
    info = {
        "spacing_mm": float(spacing_mm),
        "extension_mm": ext.distance_mm,
        "net_nodes": net.info["nodes"],
        "nodes": int(ok_node.sum()),
        "outline_nodes": int(trimmed.on_outline[ok_node].sum()),
        "unplaced_nodes": int((~ok_node).sum()),
        "unplaced_edges": int((~ok_edge).sum()),
        "convex_edges": int(((theta > 0) & ~straight).sum()),
        "concave_edges": int(((theta < 0) & ~straight).sum()),
        "straight_edges": int(straight.sum()),
        "max_bend_angle_rad": float(np.abs(theta).max()) if len(theta) else 0.0,
        "max_arc_curvature_per_mm": float(arc_k.max()) if len(arc_k) else 0.0,
        "curvature_limit_per_mm": MAX_BENDING_CURVATURE_PER_MM,
        "exceeds_curvature_limit": bool(len(arc_k) and arc_k.max() > MAX_BENDING_CURVATURE_PER_MM),
        "flat_length_max_rel_error": _max_rel_error(flat),
        "midpoint_ray_misses": int((~arcs.ray_hit[ok_edge]).sum()),
        "arc_midpoints_3d": arcs.midpoint[ok_edge],  # with vertices_3d: each beam's arc (fidelity)
        "mesh_edge_mm": _median_edge_mm(surface),
        **{k: v for k, v in trimmed.info.items()},
        "net": {k: v for k, v in net.info.items()},
    }
    flat.info.update(info)
    return flat


def _notes(info: dict) -> list[str]:
    """One-line warnings for the report."""
    notes = []
    k = max(info["max_principal_curvature_per_mm"], info["max_arc_curvature_per_mm"])
    if info["exceeds_curvature_limit"]:
        notes.append(f"the surface curves up to {k:.4f}/mm, beyond the bending method's "
                     f"{info['curvature_limit_per_mm']:g}/mm (profile): those beams cannot bend far enough")
    if info["unplaced_nodes"]:
        notes.append(f"{info['unplaced_nodes']} net nodes could not be laid flat (their edge circles do "
                     "not meet); their beams are left out")
    if info["open_edges"]:
        notes.append(f"the net stopped short of the outline in {info['open_edges']} places: a Chebyshev "
                     "net grows from one centre and cannot cross a gap in the surface (a C or U outline) "
                     "or shear flat; split the part or raise the extension")
    if info["mesh_edge_mm"] > info["spacing_mm"]:
        notes.append(f"mesh edges ({info['mesh_edge_mm']:.1f} mm) are long for a {info['spacing_mm']:g} mm net: "
                     "bend angles come from fitted normals; a finer export measures them better")
    return notes


def _max_rel_error(flat: FlatMesh) -> float:
    if len(flat.edges) == 0:
        return 0.0
    return float(np.max(np.abs(flat.flat_length_mm - flat.target_length_mm) / flat.target_length_mm))


def _median_edge_mm(surface: Surface) -> float:
    tri = surface.vertices[surface.faces]
    return float(np.median(np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)))
