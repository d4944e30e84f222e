"""How far each piece's beams are from its part of the surface, with the measure of one piece.

The whole's figure is :mod:`fourdmesh.pattern.fidelity`'s, from the same samples; each sample
is then given to one piece, so that every piece's largest distance is at most the whole's and
the largest over the pieces *is* the whole's (a piece cannot be reported nearer than it is):

* shrinkage (Hausdorff): a point of the input surface belongs to the piece(s) whose faces of
  the beam mesh are nearest to it; a point of the beam mesh to the piece(s) it lies on (a cut's
  vertices are both pieces');
* bending (farthest surface point from a beam): a point of the surface belongs to the piece
  whose beam is nearest (both, on a cut beam: its halves are the same beam).

Percentages are of the whole surface's diagonal, as for one piece.
"""

from __future__ import annotations

import numpy as np

from ..pattern.fidelity import Fidelity, arc_points, diagonal_mm, surface_samples


def _mesh_distance(P: np.ndarray, V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import igl

    d2, face, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(P, dtype=np.float64),
                                                  np.ascontiguousarray(V, dtype=np.float64),
                                                  np.ascontiguousarray(F, dtype=np.int64))
    return np.sqrt(np.maximum(d2, 0.0)), np.asarray(face, dtype=np.int64)


class ShrinkageMeasure:
    """The Hausdorff distance between the input surface and the beam mesh, kept per sample so
    that it can be shared out among the pieces once the cut is known."""

    def __init__(self, surface, mesh):
        self.a = surface_samples(surface.vertices, surface.faces)
        self.b = surface_samples(mesh.vertices, mesh.faces, seed=1)  # as pattern.fidelity.shrinkage_fidelity
        self.to_beams, _ = _mesh_distance(self.a, mesh.vertices, mesh.faces)
        self.to_surface, _ = _mesh_distance(self.b, surface.vertices, surface.faces)
        self.mesh = mesh
        self.diagonal = diagonal_mm(surface.vertices)

    @property
    def whole(self) -> Fidelity:
        return Fidelity(max_mm=float(max(self.to_beams.max(), self.to_surface.max())),
                        mean_mm=float(self.to_beams.mean()), diagonal_mm=self.diagonal, measure="hausdorff")

    def pieces(self, face_piece: np.ndarray, n_pieces: int) -> list[Fidelity]:
        """A point of the surface is a piece's when that piece's beams are (one of) the nearest; a
        point of the beam mesh when it lies on the piece (on a cut, both pieces have it)."""
        face_piece = np.asarray(face_piece)
        V, F = self.mesh.vertices, self.mesh.faces
        tol = 1e-9 * max(self.diagonal, 1.0)
        out = []
        for p in range(n_pieces):
            faces = F[face_piece == p]
            to_piece, _ = _mesh_distance(self.a, V, faces)
            on_piece, _ = _mesh_distance(self.b, V, faces)
            near = self.to_beams[to_piece <= self.to_beams + tol]
            on = self.to_surface[on_piece <= tol]
            worst = max(near.max(initial=0.0), on.max(initial=0.0))
            out.append(Fidelity(max_mm=float(worst), mean_mm=float(near.mean()) if len(near) else 0.0,
                                diagonal_mm=self.diagonal, measure="hausdorff"))
        return out


def bending_pieces(surface, net, piece_edges: list[np.ndarray]) -> tuple[Fidelity, list[Fidelity]]:
    """The whole net's measure and each piece's: ``piece_edges[p]`` are the net's edges piece p prints."""
    from scipy.spatial import cKDTree

    diag = diagonal_mm(surface.vertices)
    pts = surface_samples(surface.vertices, surface.faces)
    v3 = np.asarray(net.vertices_3d, float)
    info = net.info
    mid_all = info.get("arc_midpoints_3d") if isinstance(info, dict) else getattr(info, "arc_midpoints_3d", None)
    d = np.full((len(piece_edges), len(pts)), np.inf)
    for p, idx in enumerate(piece_edges):
        idx = np.asarray(idx, dtype=np.int64)
        if not len(idx):
            continue
        s, e = v3[net.edges[idx, 0]], v3[net.edges[idx, 1]]
        mid = (s + e) / 2 if mid_all is None or len(mid_all) != len(net.edges) else np.asarray(mid_all, float)[idx]
        d[p], _ = cKDTree(arc_points(s, mid, e)).query(pts)
    nearest = d.min(axis=0)
    whole = Fidelity(max_mm=float(nearest.max()), mean_mm=float(nearest.mean()), diagonal_mm=diag,
                     measure="surface to beam")
    out = []
    for p in range(len(piece_edges)):
        mine = d[p][d[p] <= nearest]  # exactly the nearest: the same points of the same arcs
        out.append(Fidelity(max_mm=float(mine.max(initial=0.0)), mean_mm=float(mine.mean()) if len(mine) else 0.0,
                            diagonal_mm=diag, measure="surface to beam"))
    return whole, out


def piece_info(piece_fid: Fidelity, whole: Fidelity, bound_mm: float | None, name: str, n_pieces: int) -> dict:
    """stage_info entries for a piece's report (report.fidelity_summary reads them)."""
    part = (f"{name} of {n_pieces}: measured on its part of the surface; the pieces together "
            f"{whole.max_mm:.2f} mm = {whole.max_pct:.2f} %")
    fid = {**piece_fid.as_dict(), "part": part}
    density = {"max_deviation_mm": bound_mm, "decided_by": "the pieces' search (the top report.txt)",
               "message": f"{name}: {piece_fid.max_mm:.2f} mm = {piece_fid.max_pct:.2f} % of the whole's diagonal; "
                          + part}
    return {"fidelity": fid, "density": density}
