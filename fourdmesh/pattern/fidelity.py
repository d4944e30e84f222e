"""How faithful a pattern is to its surface, in mm and in % of the surface's bounding-box diagonal.

* Shrinkage: the beams run along the edges of the decimated triangle mesh, and the triggered
  part is that mesh: the symmetric Hausdorff distance between the input surface and it,
  estimated on dense samples of both (every vertex, every face centroid and area-weighted
  random points, seeded), with exact point-to-triangle distances (libigl).
* Bending: the part is a net of arcs with holes between them: the largest distance from a
  point of the surface to the nearest beam centre line (arcs sampled densely in 3D, a KD-tree).

Both give the mean too (surface points to the beams/mesh). ``--max-deviation`` bounds the
largest: ``parse_max_deviation`` reads "2%" (of the diagonal) or a plain number of mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import UserError

# Defaults of --max-deviation, in % of the diagonal. A triangle mesh must stay close to the
# surface (the 2 %); a bending net is an open grid of arcs, and its measure is the size
# of its holes -- about half the net spacing, which the bend per mm of actuator room bounds from
# below (a 60 mm cap needs a 21 mm net: 11 mm, 12 % of its 96 mm diagonal). The search takes
# the finest feasible net anyway; the bound only refuses nets coarser than that.
DEFAULT_MAX_DEVIATION_PCT = {"shrinkage": 2.0, "bending": 15.0}

_SAMPLES = 20000  # area-weighted points per surface, besides vertices and centroids
_ARC_STEP_MM = 0.5


@dataclass(frozen=True)
class Fidelity:
    max_mm: float  # Hausdorff (shrinkage) / farthest surface point from a beam (bending)
    mean_mm: float  # mean distance of surface points to the beam mesh / beams
    diagonal_mm: float
    measure: str  # "hausdorff" | "surface to beam"

    @property
    def max_pct(self) -> float:
        return 100.0 * self.max_mm / self.diagonal_mm if self.diagonal_mm > 0 else math.inf

    @property
    def mean_pct(self) -> float:
        return 100.0 * self.mean_mm / self.diagonal_mm if self.diagonal_mm > 0 else math.inf

    def as_dict(self) -> dict:
        return {"measure": self.measure, "max_mm": round(self.max_mm, 3), "max_pct_of_diagonal": round(self.max_pct, 3),
                "mean_mm": round(self.mean_mm, 3), "mean_pct_of_diagonal": round(self.mean_pct, 3),
                "diagonal_mm": round(self.diagonal_mm, 3)}


def diagonal_mm(vertices: np.ndarray) -> float:
    return float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))


def parse_max_deviation(value) -> tuple[float, str]:
    """``"2%"`` -> (2.0, "%"); ``"3.5"``, ``"3.5mm"`` or 3.5 -> (3.5, "mm")."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        number, unit = float(value), "mm"
    else:
        text = str(value).strip().lower()
        unit = "%" if text.endswith("%") else "mm"
        text = text.removesuffix("%").removesuffix("mm").strip()
        try:
            number = float(text)
        except ValueError:
            number = math.nan
    if not (math.isfinite(number) and number > 0):
        raise UserError(f"--max-deviation {value!r}: give a positive number of mm (e.g. 3.5) or a percentage "
                        "of the surface's bounding-box diagonal (e.g. 2%)")
    return number, unit


def max_deviation_mm(value, method: str, vertices: np.ndarray) -> float:
    """The bound in mm for this surface (None: the method's default percentage)."""
    number, unit = ((DEFAULT_MAX_DEVIATION_PCT[method], "%") if value is None else parse_max_deviation(value))
    return number * diagonal_mm(vertices) / 100.0 if unit == "%" else number


def surface_samples(V: np.ndarray, F: np.ndarray, n: int = _SAMPLES, seed: int = 0) -> np.ndarray:
    """Vertices, face centroids and ``n`` area-weighted random points (reproducible)."""
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(F), size=n, p=area / area.sum()) if area.sum() > 0 else np.zeros(0, int)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", w, tri[pick])
    return np.vstack([V, tri.mean(axis=1), pts])


def _point_mesh_distance(P: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    import igl

    out = igl.point_mesh_squared_distance(np.ascontiguousarray(P, dtype=np.float64),
                                          np.ascontiguousarray(V, dtype=np.float64),
                                          np.ascontiguousarray(F, dtype=np.int64))
    return np.sqrt(np.maximum(out[0], 0.0))


def max_point_mesh_distance(P: np.ndarray, V: np.ndarray, F: np.ndarray) -> float:
    """``_point_mesh_distance(P, V, F).max()``, the same number, with the exact distances taken
    only for the points that can hold the largest and only to the faces near them.

    A point's distance d to the mesh is at most u, its distance to the nearest vertex (a point
    of the mesh). Every point of a triangle whose edges are at most R long is within R / sqrt(3)
    of one of its corners (its circumradius when it is acute, half its longest edge otherwise),
    so the nearest triangle has a corner within u + R / sqrt(3) of the point -- or is one of the
    few longer than R (twice the median longest edge), which are searched for every point. The points with
    the largest u are measured first; only the others whose u exceeds the largest distance found
    so far can hold the maximum. Where those are too many (a mesh whose distance to the points
    is below its vertex spacing, as the bench's leaf), u is taken again to the nearest vertex or
    face centroid, which lies on the mesh too. On a dense input (the 100k-face bench files) this
    skips building the search tree of the whole surface: 0.2-0.3 s -> 0.06-0.1 s.
    """
    from scipy.spatial import cKDTree

    if len(P) == 0:
        return -math.inf
    tri = V[F]  # each corner gathered once (not twice per edge)
    longest2 = np.max([((tri[:, k] - tri[:, (k + 1) % 3]) ** 2).sum(axis=1) for k in range(3)], axis=0)
    # The few long triangles (a scan's filled holes, its outline) are always searched, so that the
    # ball around a point need only reach the corners of the others.
    short2 = min(float(longest2.max()), 4.0 * float(np.median(longest2)))
    always = longest2 > short2
    reach = math.sqrt(short2 / 3.0) * (1.0 + 1e-9) + 1e-12  # a hair over, for round-off
    tree = cKDTree(V)
    upper, _ = tree.query(P)

    def near_faces(idx):
        near = tree.query_ball_point(P[idx], upper[idx] + reach)
        close = np.zeros(len(V), dtype=bool)
        close[np.concatenate([np.asarray(n, dtype=np.int64) for n in near])] = True
        faces = F[close[F].any(axis=1) | always]
        return faces if len(faces) <= len(F) // 4 else None  # else the whole query is as cheap

    order = np.argsort(-upper, kind="stable")
    faces = near_faces(order[:64])
    if faces is not None:
        found = float(_point_mesh_distance(P[order[:64]], V, faces).max())
        rest = order[64:][upper[order[64:]] > found]
        faces = near_faces(rest) if len(rest) else F[:0]
        if faces is None:
            centroids, _ = cKDTree(tri.mean(axis=1)).query(P[rest])
            upper[rest] = np.minimum(upper[rest], centroids)
            rest = rest[upper[rest] > found]
            faces = near_faces(rest) if len(rest) else F[:0]
        if faces is not None:
            more = _point_mesh_distance(P[rest], V, faces) if len(rest) else np.zeros(0)
            return max(found, float(more.max(initial=-math.inf)))
    return float(_point_mesh_distance(P, V, F).max())


def shrinkage_fidelity(surface, mesh, *, samples: int = _SAMPLES) -> Fidelity:
    """Symmetric Hausdorff distance between the input surface and the beam (decimated) mesh."""
    a = surface_samples(surface.vertices, surface.faces, samples)
    b = surface_samples(mesh.vertices, mesh.faces, samples, seed=1)
    to_beams = _point_mesh_distance(a, mesh.vertices, mesh.faces)
    to_surface = max_point_mesh_distance(b, surface.vertices, surface.faces)  # only its largest counts
    return Fidelity(max_mm=float(max(to_beams.max(), to_surface)), mean_mm=float(to_beams.mean()),
                    diagonal_mm=diagonal_mm(surface.vertices), measure="hausdorff")


def arc_points(start: np.ndarray, mid: np.ndarray, end: np.ndarray, step_mm: float = _ARC_STEP_MM) -> np.ndarray:
    """Points every ``step_mm`` along the circular arcs through (start, mid, end), all arcs at once
    (a straight segment where the three points are in line)."""
    a, b = start - mid, end - mid
    axb = np.cross(a, b)
    den = 2.0 * np.einsum("ij,ij->i", axb, axb)
    chord = np.linalg.norm(end - start, axis=1)
    ok = den > 1e-12 * np.maximum(chord, 1e-9) ** 4
    with np.errstate(divide="ignore", invalid="ignore"):
        centre = mid + np.where(ok[:, None], (np.cross(np.einsum("ij,ij->i", a, a)[:, None] * b
                                                       - np.einsum("ij,ij->i", b, b)[:, None] * a, axb))
                                / den[:, None], 0.0)
    r_s, r_e = start - centre, end - centre
    radius = np.linalg.norm(r_s, axis=1)
    # Angle from start to end through mid: the arc's sweep.
    normal = np.cross(r_s, mid - centre)
    cos_t = np.einsum("ij,ij->i", r_s, r_e) / np.maximum(radius ** 2, 1e-300)
    sweep = np.arccos(np.clip(cos_t, -1, 1))
    past = np.einsum("ij,ij->i", np.cross(r_s, r_e), normal) < 0
    sweep = np.where(past, 2 * math.pi - sweep, sweep)
    length = np.where(ok, radius * sweep, chord)
    n = np.maximum(2, np.ceil(length / step_mm).astype(int) + 1)
    idx = np.repeat(np.arange(len(start)), n)
    t = np.concatenate([np.linspace(0.0, 1.0, k) for k in n])
    straight = start[idx] + t[:, None] * (end - start)[idx]
    # Rotate r_s about the arc's axis by t * sweep (Rodrigues, the axis is perpendicular to r_s).
    axis = normal / np.maximum(np.linalg.norm(normal, axis=1), 1e-300)[:, None]
    ang = (t * sweep[idx])[:, None]
    rs = r_s[idx]
    bent = centre[idx] + rs * np.cos(ang) + np.cross(axis[idx], rs) * np.sin(ang)
    return np.where(ok[idx, None], bent, straight)


def bending_fidelity(surface, flat, *, samples: int = _SAMPLES) -> Fidelity:
    """Largest and mean distance from the surface to the nearest beam of a bending net."""
    from scipy.spatial import cKDTree

    v3 = flat.vertices_3d
    if len(flat.edges) == 0:  # a net too coarse to keep one beam on the surface follows none of it
        return Fidelity(max_mm=math.inf, mean_mm=math.inf, diagonal_mm=diagonal_mm(surface.vertices),
                        measure="surface to beam")
    s, e = v3[flat.edges[:, 0]], v3[flat.edges[:, 1]]
    mid = getattr(flat.info, "arc_midpoints_3d", None)  # BendingStats; a hand-made net has none
    mid = (s + e) / 2 if mid is None or len(mid) != len(s) else np.asarray(mid, dtype=float)
    tree = cKDTree(arc_points(s, mid, e))
    d, _ = tree.query(surface_samples(surface.vertices, surface.faces, samples))
    return Fidelity(max_mm=float(d.max()), mean_mm=float(d.mean()), diagonal_mm=diagonal_mm(surface.vertices),
                    measure="surface to beam")
