"""Is a triangle mesh one open disk? Edge/vertex incidence and the one-line refusals.

The shrinkage method flattens the surface with a conformal map, which needs a topological
disk: one boundary loop, no enclosure, no holes, no periodic frame (a band), one piece,
manifold. The bending method trims its net to the outline, so it needs the same.
"""

from __future__ import annotations

import numpy as np

from fourdmesh.errors import SurfaceError
from fourdmesh.mesh.surface import Surface


def check_arrays(where: str, v: np.ndarray, f: np.ndarray) -> None:
    """Finite coordinates and face indices that exist (faces non-empty)."""
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v).all(axis=1)).sum())
        raise SurfaceError(f"{where}: {bad} vertices have NaN or infinite coordinates; re-export the mesh")
    if f.min() < 0 or f.max() >= len(v):
        raise SurfaceError(f"{where}: faces refer to vertices that do not exist; the file is corrupt")


class Topology:
    """Edge/vertex incidence of a triangle list, computed once (vectorised)."""

    def __init__(self, faces: np.ndarray, n_vertices: int):
        self.faces = faces
        self.n_vertices = n_vertices
        he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])  # half-edges
        # 1D integer keys: np.unique on int64 is far faster than on rows (axis=0).
        lo, hi = np.minimum(he[:, 0], he[:, 1]), np.maximum(he[:, 0], he[:, 1])
        keys, inv, counts = np.unique(lo * n_vertices + hi, return_inverse=True, return_counts=True)
        self.edges = np.column_stack([keys // n_vertices, keys % n_vertices])
        self.edge_face_count = counts
        self.half_edges, self.half_edge_to_edge = he, inv.ravel()
        self.non_manifold_edges = int((counts > 2).sum())
        # Two faces sharing an edge agree when they run it in opposite directions.
        directed = np.sort(he[:, 0] * n_vertices + he[:, 1])
        self.consistent = bool((directed[1:] != directed[:-1]).all())
        self.boundary_edges = self.edges[counts == 1]

    @property
    def euler_characteristic(self) -> int:
        used = int((np.bincount(self.faces.ravel(), minlength=self.n_vertices) > 0).sum())
        return int(used - len(self.edges) + len(self.faces))

    def piece_sizes(self) -> np.ndarray:
        """Triangles per connected piece, largest first."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        e = self.edges
        g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(self.n_vertices,) * 2)
        _, labels = connected_components(g, directed=False)
        sizes = np.bincount(labels[self.faces[:, 0]])
        return np.sort(sizes[sizes > 0])[::-1]

    def non_manifold_vertices(self) -> np.ndarray:
        """Vertices whose faces form more than one fan (a bow-tie), for edge-manifold meshes."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        f = len(self.faces)
        # Corner (face, k) ids: 3*face + k, with k the position of the vertex in the face.
        # Half-edge h = j*f + face runs from corner (face, j) to corner (face, (j+1)%3).
        order = np.argsort(self.half_edge_to_edge, kind="stable")
        e_sorted = self.half_edge_to_edge[order]
        pair = np.flatnonzero(e_sorted[1:] == e_sorted[:-1])
        h1, h2 = order[pair], order[pair + 1]
        face1, j1 = h1 % f, h1 // f
        face2, j2 = h2 % f, h2 // f
        tail1 = 3 * face1 + j1
        head1 = 3 * face1 + (j1 + 1) % 3
        tail2 = 3 * face2 + j2
        head2 = 3 * face2 + (j2 + 1) % 3
        # Link corners at the same vertex across the shared edge (either orientation).
        corner_vertex = self.faces.ravel()
        same = corner_vertex[tail1] == corner_vertex[tail2]
        a = np.where(same, tail2, head2)
        b = np.where(same, head2, tail2)
        rows = np.concatenate([tail1, head1])
        cols = np.concatenate([a, b])
        g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * f, 3 * f))
        _, labels = connected_components(g, directed=False)
        fan_keys = np.sort(corner_vertex * (labels.max() + 1) + labels)  # sort, not np.unique: 30x faster
        fan_keys = fan_keys[np.r_[True, fan_keys[1:] != fan_keys[:-1]]]
        fans = fan_keys // (labels.max() + 1)
        return np.flatnonzero(np.bincount(fans, minlength=self.n_vertices) > 1)

    def boundary_loop_labels(self) -> np.ndarray:
        """Loop label of each boundary edge (loops are components: vertices must be manifold)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        be = self.boundary_edges
        if len(be) == 0:
            return np.zeros(0, dtype=np.int64)
        g = coo_matrix((np.ones(len(be)), (be[:, 0], be[:, 1])), shape=(self.n_vertices,) * 2)
        _, labels = connected_components(g, directed=False)
        return np.unique(labels[be[:, 0]], return_inverse=True)[1].ravel()

    def boundary_loops(self) -> list[np.ndarray]:
        """Boundary loops as ordered vertex index arrays, each running the way its faces do.

        libigl walks each loop's own edges (``edges_to_path``, under a millisecond), not the
        whole mesh (``boundary_loop_all`` builds the face adjacency first: 0.15 s at 100k faces).
        """
        lab = self.boundary_loop_labels()
        if len(lab) == 0:
            return []
        import igl

        order = np.argsort(lab, kind="stable")
        splits = np.flatnonzero(np.diff(lab[order])) + 1
        directed = set(zip(*self.half_edges[self.edge_face_count[self.half_edge_to_edge] == 1].T.tolist()))
        loops = []
        for idx in np.split(order, splits):
            path = np.asarray(igl.edges_to_path(self.boundary_edges[idx])[0], dtype=np.int64)[:-1]  # closed: drop repeat
            if (int(path[0]), int(path[1])) not in directed:
                path = path[::-1]
            loops.append(path)
        return loops


# Both methods need it: the conformal map a boundary to free, the Chebyshev net an outline to trim to.
_DISK = "a 4DMesh design needs an open surface that is one disk"


def check_open_disk(surface: Surface) -> Topology:
    """Refuse, with one line naming the problem, anything but one manifold open disk; the
    disk's :class:`Topology` (its outline, for one) for the caller that wants more of it."""
    where = surface.source or "surface"
    v, f = surface.vertices, surface.faces
    if len(f) == 0:
        if len(v):
            raise SurfaceError(f"{where}: this is a point cloud ({len(v)} points, no triangles); "
                               "export the surface as a mesh")
        raise SurfaceError(f"{where}: the mesh is empty (no triangles)")
    check_arrays(where, v, f)
    unused = int((np.bincount(f.ravel(), minlength=len(v)) == 0).sum())
    if unused:
        raise SurfaceError(f"{where}: {unused} vertices belong to no triangle; remove them (load_surface does)")
    _check_degenerate(where, v, f)
    topo = Topology(f, len(v))
    if topo.non_manifold_edges:
        a, b = topo.edges[np.flatnonzero(topo.edge_face_count > 2)[0]]
        raise SurfaceError(f"{where}: {topo.non_manifold_edges} non-manifold edges (shared by more than "
                           f"two triangles, e.g. vertices {int(a)}-{int(b)}); {_DISK}")
    sizes = topo.piece_sizes()
    if len(sizes) > 1:
        raise SurfaceError(f"{where}: the mesh has {len(sizes)} separate pieces (the largest has "
                           f"{int(sizes[0])} of {len(f)} triangles); {_DISK}: keep one piece or join them")
    bowties = topo.non_manifold_vertices()
    if len(bowties):
        raise SurfaceError(f"{where}: {len(bowties)} non-manifold vertices (triangles meeting only at a "
                           f"point, e.g. vertex {int(bowties[0])}); {_DISK}")
    if not topo.consistent:
        raise SurfaceError(f"{where}: the triangles cannot be oriented consistently (a Moebius-like "
                           f"surface); {_DISK}")
    _check_disk_topology(where, v, topo)
    return topo


def _check_degenerate(where: str, v: np.ndarray, f: np.ndarray) -> None:
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area2 = np.linalg.norm(cross, axis=1)
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    # Relative: a zero-area face is one whose area is round-off next to the part's size.
    zero = repeated | (area2 <= 1e-12 * max(diag, 1e-300) ** 2)
    if zero.any():
        raise SurfaceError(f"{where}: {int(zero.sum())} degenerate (zero-area) triangles, e.g. face "
                           f"{int(np.flatnonzero(zero)[0])}; clean the mesh before exporting it")


def _check_disk_topology(where: str, v: np.ndarray, topo: Topology) -> None:
    loops = topo.boundary_loop_labels()
    n_loops = int(loops.max()) + 1 if len(loops) else 0
    chi = topo.euler_characteristic
    if n_loops == 0:
        raise SurfaceError(f"{where}: the surface forms an enclosure (it has no boundary); {_DISK}: "
                           "cut it open")
    genus = (2 - chi - n_loops) // 2
    if genus > 0:
        raise SurfaceError(f"{where}: the surface has {genus} handle(s) (Euler characteristic {chi}); {_DISK}")
    if n_loops == 2:
        a, b = sorted(topo.boundary_loops(), key=lambda lp: _loop_length(v, lp))
        if _loops_are_band_ends(v, a, b):
            raise SurfaceError(
                f"{where}: the surface has a periodic frame: it is a band (like a cylinder or a "
                f"lampshade ring) with two boundary loops ({len(a)} and {len(b)} vertices) and Euler "
                f"characteristic 0; {_DISK}: cut it open along a seam")
    if n_loops > 1:
        raise SurfaceError(f"{where}: the surface has {n_loops - 1} interior hole(s) ({n_loops} boundary "
                           f"loops); {_DISK}: fill the holes or cut from each hole to the outline")


def _loop_length(v: np.ndarray, loop: np.ndarray) -> float:
    d = v[np.roll(loop, -1)] - v[loop]
    return float(np.linalg.norm(d, axis=1).sum())


def _loops_are_band_ends(v: np.ndarray, short: np.ndarray, long: np.ndarray) -> bool:
    """An annulus is a band if its loops are two ends, a holed plate if one sits inside the other.

    Topology alone cannot tell them apart (both have Euler characteristic 0); geometry can:
    the ends of a band lie apart along the normal of the longer loop's plane, a hole lies in it.
    """
    pts = v[long]
    centre = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
    normal = vt[-1]
    radius = _loop_length(v, long) / (2 * np.pi)
    offset = abs(float((v[short].mean(axis=0) - centre) @ normal))
    return offset > 0.25 * radius
