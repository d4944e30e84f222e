"""Bending method, shared geometry: closest points, fitted normals and curvature, rays on a mesh
(:class:`MeshQuery`), used by every stage of :mod:`fourdmesh.flatten.chebyshev`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import igl
import numpy as np
from scipy.spatial import cKDTree

from fourdmesh.mesh.surface import Surface
from .stats import ExtendStats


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


def unit_rows(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, v / n, 0.0)


def row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", a, b)


def size_mm(vertices: np.ndarray) -> float:
    return float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))


def quadric_fit(vertices: np.ndarray, origin: np.ndarray, t1: np.ndarray, t2: np.ndarray, normal: np.ndarray,
                idx: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Weighted least-squares height fields h = a u^2 + b uv + c v^2 + d u + e v + g, one per
    row: (u, v, h) are the coordinates of ``vertices[idx[r]]`` in the frame (t1, t2, normal)
    at ``origin[r]``. Returns (m, 6) coefficients (a, b, c, d, e, g); NaN rows where singular."""
    d = vertices[idx] - origin[:, None, :]
    u, v, h = row_dot(d, t1[:, None]), row_dot(d, t2[:, None]), row_dot(d, normal[:, None])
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
    t1 = unit_rows(np.cross(N, helper))
    t2 = np.cross(N, t1)
    w = 1.0 / (1.0 + (dist / (dist[:, -1:] + 1e-300)) ** 2)  # nearer vertices count more
    coef = quadric_fit(P, P, t1, t2, N, idx, w)
    fitted = unit_rows(N - coef[:, 3:4] * t1 - coef[:, 4:5] * t2)
    ok = np.isfinite(fitted).all(axis=1) & (row_dot(fitted, N) > math.cos(math.radians(30)))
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
        self.face_normals = self.up_sign * unit_rows(cross)
        vn = self.up_sign * np.nan_to_num(igl.per_vertex_normals(self.V, self.F))
        self.vertex_curvature = np.full(len(self.V), np.nan)  # max |principal curvature|, 1/mm
        if fit_normals:
            vn, self.vertex_curvature = fitted_vertex_frames(self.V, vn, self.F)
        self.vertex_normals = vn
        self.size_mm = size_mm(self.V)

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
        n = unit_rows(n)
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
        off = row_dot(points_on_faces[:, None, :] - tri, vn)  # (p, 3)
        return points_on_faces - 0.5 * np.einsum("pk,pk,pkd->pd", w, off, vn)

    def ray_nearest(self, origins: np.ndarray, directions: np.ndarray,
                    reach_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The hit nearest each origin on the line origin + t * direction, |t| < reach_mm.

        Rays start ``reach_mm`` before and after the origin (a ray starting on the surface
        can miss it). Returns (points, hit mask); points are NaN where the line misses.
        """
        o = np.ascontiguousarray(origins, dtype=np.float64)
        d = np.ascontiguousarray(unit_rows(directions), dtype=np.float64)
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
    def stats(self) -> ExtendStats:
        return ExtendStats(extension_mm=self.distance_mm, band_faces=len(self.surface.faces) - self.n_original_faces)

    @property
    def outline_segments(self) -> np.ndarray:
        k = len(self.outline)
        return np.column_stack([np.arange(k), (np.arange(k) + 1) % k]).astype(np.int64)
