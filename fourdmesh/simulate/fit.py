"""Best rigid fit of the predicted net onto the target, and the deviation that remains."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Fit:
    rotation: np.ndarray  # (3, 3), det -1 when the fit mirrors
    translation: np.ndarray  # (3,)
    mirrored: bool
    fitted: np.ndarray  # (n, 3) predicted points moved onto the target
    per_node_mm: np.ndarray  # (n,)
    mean_mm: float
    max_mm: float
    rms_mm: float
    diagonal_mm: float  # of the target's bounding box

    @property
    def mean_pct(self) -> float:
        return 100.0 * self.mean_mm / self.diagonal_mm if self.diagonal_mm > 0 else 0.0

    @property
    def max_pct(self) -> float:
        return 100.0 * self.max_mm / self.diagonal_mm if self.diagonal_mm > 0 else 0.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points) @ self.rotation.T + self.translation

    def apply_vectors(self, vectors: np.ndarray) -> np.ndarray:
        return np.asarray(vectors) @ self.rotation.T


def kabsch(p: np.ndarray, q: np.ndarray, *, allow_mirror: bool) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising sum |R p + t - q|^2; R proper unless ``allow_mirror`` and a mirror fits better."""
    pc, qc = p.mean(axis=0), q.mean(axis=0)
    u, _, vt = np.linalg.svd((p - pc).T @ (q - qc))
    if allow_mirror:
        rot = vt.T @ u.T  # orthogonal Procrustes over O(3): a mirror when it fits better
    else:
        d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0
        rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rot, qc - pc @ rot.T


def best_fit(predicted: np.ndarray, target: np.ndarray, *, allow_mirror: bool = True) -> Fit:
    """Least-squares rigid motion (and, when it fits better, a mirror) of ``predicted`` onto ``target``."""
    p, q = np.asarray(predicted, float), np.asarray(target, float)
    rot, t = kabsch(p, q, allow_mirror=allow_mirror)
    fitted = p @ rot.T + t
    dev = np.linalg.norm(fitted - q, axis=1)
    diag = float(np.linalg.norm(np.ptp(q, axis=0))) if len(q) else 0.0
    return Fit(rotation=rot, translation=t, mirrored=bool(np.linalg.det(rot) < 0), fitted=fitted,
               per_node_mm=dev, mean_mm=float(dev.mean()) if len(dev) else 0.0,
               max_mm=float(dev.max(initial=0.0)), rms_mm=float(np.sqrt(np.mean(dev**2))) if len(dev) else 0.0,
               diagonal_mm=diag)


def flat_triangles(vertices_2d: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Triangles covering the flat net (Delaunay, less those bridging its outline's bays), CCW."""
    from scipy.spatial import Delaunay, QhullError

    v = np.asarray(vertices_2d, float)
    if len(v) < 3:
        return np.zeros((0, 3), int)
    try:
        tri = Delaunay(v).simplices
    except QhullError:
        return np.zeros((0, 3), int)
    e = np.asarray(edges, int).reshape(-1, 2)
    longest = float(np.max(np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1), initial=0.0)) if len(e) else np.inf
    sides = np.stack([np.linalg.norm(v[tri[:, k]] - v[tri[:, (k + 1) % 3]], axis=1) for k in range(3)], axis=1)
    tri = tri[sides.max(axis=1) <= 1.5 * longest + 1e-9]
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    cw = ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]) < 0
    tri[cw] = tri[cw][:, [0, 2, 1]]
    return tri


def vertex_normals(vertices_2d: np.ndarray, vertices_3d: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Unit normal of the 3D net at each vertex, on the side the flat net's +z goes to.

    Area-weighted over the flat net's triangles lifted to 3D: a triangle counter-clockwise in
    the flat plane has its 3D normal on the side its flat normal (+z) maps to.
    """
    v3 = np.asarray(vertices_3d, float)
    tri = flat_triangles(vertices_2d, edges)
    nrm = np.zeros_like(v3)
    if len(tri):
        fn = np.cross(v3[tri[:, 1]] - v3[tri[:, 0]], v3[tri[:, 2]] - v3[tri[:, 0]])
        for k in range(3):
            np.add.at(nrm, tri[:, k], fn)
    size = np.linalg.norm(nrm, axis=1)
    nrm[size == 0] = (0.0, 0.0, 1.0)
    return nrm / np.maximum(np.linalg.norm(nrm, axis=1), 1e-300)[:, None]
