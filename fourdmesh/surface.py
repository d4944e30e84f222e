"""The target surface: load a CAD mesh, check it is one open disk, decimate it.

The shrinkage method flattens the surface with a conformal map, which needs a topological
disk: one boundary loop, no enclosure, no holes, no periodic frame (a band), one piece,
manifold. Everything here works in millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fourdmesh.errors import SurfaceError


@dataclass
class Surface:
    """A triangle mesh in millimetres; ``source`` names where it came from (for messages)."""

    vertices: np.ndarray  # (n, 3) float64, mm
    faces: np.ndarray  # (f, 3) int64
    source: str = ""

    def __post_init__(self):
        self.vertices = _as_rows(self.vertices, np.float64, "vertices")
        self.faces = _as_rows(self.faces, np.int64, "faces")


def _as_rows(a, dtype, name: str) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=dtype)
    if a.size == 0:
        return a.reshape(0, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        # A quad mesh or a flat list must not be silently reshaped into other triangles.
        raise ValueError(f"Surface.{name} must be an (n, 3) array, got shape {a.shape}")
    return a


UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
FORMATS = ("stl", "obj", "ply", "off", "glb")

# Shortest edge that still prints as a beam with a joint at each end and room for an
# actuator between them: about 3.5 beam widths of the default 7.3 mm beam.
MIN_PRINTABLE_EDGE_MM = 25.0


def load_surface(path, units: str = "mm") -> Surface:
    """Read a triangle mesh (STL, OBJ, PLY, OFF, GLB) and convert it to millimetres.

    Duplicate vertices of STL triangle soups are merged, unused vertices dropped and the
    winding made consistent where it can be; everything else is left to
    :func:`check_open_disk` so that the user hears what is wrong rather than a repaired mesh.
    """
    import trimesh
    from pathlib import Path

    p = Path(path)
    if units not in UNITS_TO_MM:
        raise SurfaceError(f"unknown units {units!r}; use one of {', '.join(UNITS_TO_MM)}")
    if p.is_dir():
        raise SurfaceError(f"{p}: is a folder, not a mesh file; give the STL/OBJ/PLY/OFF/GLB file itself")
    if not p.exists():
        raise SurfaceError(f"{p}: no such file")
    if not p.is_file():
        raise SurfaceError(f"{p}: not a regular file; give a mesh file")
    ext = p.suffix.lower().lstrip(".")
    if ext not in FORMATS:
        raise SurfaceError(f"{p}: unsupported format {p.suffix or '(no extension)'!r}; "
                           f"use one of {', '.join('.' + f for f in FORMATS)}")
    if p.stat().st_size == 0:
        raise SurfaceError(f"{p}: the file is empty")
    try:
        loaded = trimesh.load(str(p), file_type=ext, process=False)
    except Exception as exc:  # trimesh raises many types for garbage input
        raise SurfaceError(f"{p}: cannot read it as {ext.upper()} ({type(exc).__name__}: {exc})") from None
    vertices, faces = _mesh_arrays(loaded, p)
    return _clean(vertices * UNITS_TO_MM[units], faces, str(p))


def _mesh_arrays(loaded, p) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        geoms = list(loaded.dump()) if loaded.geometry else []
        meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
        if not meshes and any(isinstance(g, trimesh.PointCloud) for g in geoms):
            raise SurfaceError(f"{p}: this is a point cloud (no triangles); export the surface as a mesh")
        if not meshes:
            raise SurfaceError(f"{p}: no triangle mesh could be read from it (unreadable or not a mesh file)")
        loaded = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
    if isinstance(loaded, trimesh.PointCloud):
        raise SurfaceError(f"{p}: this is a point cloud ({len(loaded.vertices)} points, no triangles); "
                           "export the surface as a mesh")
    if not isinstance(loaded, trimesh.Trimesh):
        raise SurfaceError(f"{p}: no triangle mesh could be read from it ({type(loaded).__name__})")
    v = np.asarray(loaded.vertices, dtype=np.float64)
    f = np.asarray(loaded.faces, dtype=np.int64)
    if len(f) == 0 and len(v) > 0:
        raise SurfaceError(f"{p}: this is a point cloud ({len(v)} points, no triangles); "
                           "export the surface as a mesh")
    return v, f


def _check_arrays(where: str, v: np.ndarray, f: np.ndarray) -> None:
    """Finite coordinates and face indices that exist (faces non-empty)."""
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v).all(axis=1)).sum())
        raise SurfaceError(f"{where}: {bad} vertices have NaN or infinite coordinates; re-export the mesh")
    if f.min() < 0 or f.max() >= len(v):
        raise SurfaceError(f"{where}: faces refer to vertices that do not exist; the file is corrupt")


def _clean(vertices: np.ndarray, faces: np.ndarray, source: str) -> Surface:
    """Merge coincident vertices, drop unused ones, orient faces consistently."""
    import trimesh

    if len(faces) == 0:
        raise SurfaceError(f"{source}: the mesh is empty (no triangles)")
    _check_arrays(source, vertices, faces)
    m = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    # Exact-ish merge: STL stores each triangle's corners separately (float32 rounding).
    m.merge_vertices(merge_tex=True, merge_norm=True)
    m.remove_unreferenced_vertices()
    v = np.asarray(m.vertices, dtype=np.float64)
    f = np.asarray(m.faces, dtype=np.int64)
    f = _orient_consistently(f, len(v))
    return Surface(v, f, source)


def _orient_consistently(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Flip faces so that neighbours agree (BFS over edge-adjacency); leave non-manifold alone."""
    topo = _Topology(faces, n_vertices)
    if topo.non_manifold_edges or topo.consistent:
        return faces
    import trimesh

    m = trimesh.Trimesh(np.zeros((n_vertices, 3)), faces, process=False, validate=False)
    trimesh.repair.fix_winding(m)
    return np.asarray(m.faces, dtype=np.int64)


class _Topology:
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
        fan_keys = np.unique(corner_vertex * (labels.max() + 1) + labels)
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
        """Boundary loops as ordered vertex index arrays."""
        lab = self.boundary_loop_labels()
        if len(lab) == 0:
            return []
        order = np.argsort(lab, kind="stable")
        splits = np.flatnonzero(np.diff(lab[order])) + 1
        return [_order_loop(self.boundary_edges[idx]) for idx in np.split(order, splits)]


def _order_loop(edges: np.ndarray) -> np.ndarray:
    """Walk a cycle given as unordered edges (each vertex on exactly two)."""
    nbr: dict[int, list[int]] = {}
    for a, b in edges.tolist():
        nbr.setdefault(a, []).append(b)
        nbr.setdefault(b, []).append(a)
    start = int(edges[0, 0])
    loop, prev, cur = [start], -1, start
    while True:
        nxt = nbr[cur][0] if nbr[cur][0] != prev else nbr[cur][1]
        if nxt == start:
            break
        loop.append(nxt)
        prev, cur = cur, nxt
    return np.asarray(loop, dtype=np.int64)


# Both methods need it: the conformal map a boundary to free, the Chebyshev net an outline to trim to.
_DISK = "a 4DMesh design needs an open surface that is one disk"


def check_open_disk(surface: Surface) -> None:
    """Refuse, with one line naming the problem, anything but one manifold open disk."""
    where = surface.source or "surface"
    v, f = surface.vertices, surface.faces
    if len(f) == 0:
        if len(v):
            raise SurfaceError(f"{where}: this is a point cloud ({len(v)} points, no triangles); "
                               "export the surface as a mesh")
        raise SurfaceError(f"{where}: the mesh is empty (no triangles)")
    _check_arrays(where, v, f)
    unused = int((np.bincount(f.ravel(), minlength=len(v)) == 0).sum())
    if unused:
        raise SurfaceError(f"{where}: {unused} vertices belong to no triangle; remove them (load_surface does)")
    _check_degenerate(where, v, f)
    topo = _Topology(f, len(v))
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


def _check_disk_topology(where: str, v: np.ndarray, topo: _Topology) -> None:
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


def default_edge_length_mm(surface: Surface) -> float:
    """A beam length that prints: about a twelfth of the part's diagonal, never below the minimum.

    For the 300 x 150 mm lampshade this is about 28 mm (the paper's parts have edges of a few
    centimetres); small parts get MIN_PRINTABLE_EDGE_MM rather than unprintable beams.
    """
    diag = float(np.linalg.norm(surface.vertices.max(axis=0) - surface.vertices.min(axis=0)))
    return max(MIN_PRINTABLE_EDGE_MM, diag / 12.0)


def surface_area_mm2(surface: Surface) -> float:
    v, f = surface.vertices, surface.faces
    return 0.5 * float(np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def mesh_quality(surface: Surface) -> dict:
    """Edge lengths and the smallest triangle angle: what the beams and the flattening will see."""
    v, f = surface.vertices, surface.faces
    e = _Topology(f, len(v)).edges
    lengths = np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1)
    tri = v[f]
    angles = []
    for k in range(3):
        a = tri[:, (k + 1) % 3] - tri[:, k]
        b = tri[:, (k + 2) % 3] - tri[:, k]
        cos = (a * b).sum(axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return {
        "edges": int(len(e)),
        "mean_edge_length_mm": float(lengths.mean()),
        "min_edge_length_mm": float(lengths.min()),
        "max_edge_length_mm": float(lengths.max()),
        "min_angle_deg": float(np.min(angles)),
    }


def decimate(surface: Surface, *, edge_length_mm: float | None = None,
             faces: int | None = None) -> tuple[Surface, dict]:
    """Quadric edge collapse (pymeshlab) down to the beam density, keeping one disk and its outline.

    ``faces`` wins over ``edge_length_mm``; with neither, :func:`default_edge_length_mm`.
    A mesh already at or below the target is returned unchanged (nothing is refined).
    """
    entry = _input_entry(surface)
    where = surface.source or "surface"
    target = _target_faces(surface, edge_length_mm, faces, entry["area_mm2"])
    info = {"faces_before": int(len(surface.faces)), "target_faces": target,
            "edge_length_target_mm": None if faces is not None else
            float(edge_length_mm if edge_length_mm is not None else default_edge_length_mm(surface))}
    if target >= len(surface.faces):
        out = surface
    else:
        start, info["intermediate_faces"] = _intermediate(surface, entry, target)
        v, f, info["remeshed"] = _qecd(start.vertices, start.faces, target, entry["area_mm2"])
        out = Surface(v, f, surface.source)
        try:
            check_open_disk(out)
        except SurfaceError as exc:
            raise SurfaceError(f"{where}: decimating to {target} faces broke the surface "
                               f"({str(exc).split(': ', 1)[-1].split(';')[0]}); ask for more faces "
                               "(--faces) or a shorter --edge-length") from None
    info.update(faces_after=int(len(out.faces)), vertices_after=int(len(out.vertices)))
    info.update(mesh_quality(out))
    info["outline_deviation_mm"] = _polyline_deviation(entry["outline"], _boundary_polyline(out))
    return out, info


# `design` decimates the same input several times (it tries longer beams until the actuators
# fit). What does not depend on the target is kept for the next call on the same input,
# keyed by its content: that it passed the disk check, its area and outline, and an
# intermediate mesh. A dense input is first collapsed to about _MID_FACTOR times the target
# (never below _MID_MIN_FACES faces): almost all of QECD's time on a 100k-face mesh goes into
# those first collapses, and the final collapse from the intermediate gives the same outline
# and triangle quality as a direct one (measured on the 100k-face leaf and cap).
_MID_FACTOR = 10
_MID_MIN_FACES = 4000
_INPUT_CACHE: dict = {}


def _input_entry(surface: Surface) -> dict:
    import hashlib

    digest = hashlib.blake2b(surface.vertices.tobytes(), digest_size=16)
    digest.update(surface.faces.tobytes())
    key = digest.hexdigest()
    entry = _INPUT_CACHE.get(key)
    if entry is None:
        check_open_disk(surface)
        entry = {"area_mm2": surface_area_mm2(surface), "outline": _boundary_polyline(surface), "mid": None}
        _INPUT_CACHE.clear()  # one input at a time: a memo for repeated calls, not a store
        _INPUT_CACHE[key] = entry
    return entry


def _intermediate(surface: Surface, entry: dict, target: int) -> tuple[Surface, int | None]:
    need = max(_MID_FACTOR * target, _MID_MIN_FACES)
    if len(surface.faces) <= 3 * need:
        return surface, None
    mid = entry["mid"]
    if mid is None or not 0.9 * need <= len(mid.faces) <= 3 * need:  # QECD lands near, not on, its target
        mid = Surface(*_qecd(surface.vertices, surface.faces, need, entry["area_mm2"], relax_iterations=0,
                             preserve_normal=False)[:2])
        entry["mid"] = mid
    return mid, int(len(mid.faces))


def _target_faces(surface: Surface, edge_length_mm, faces, area_mm2: float | None = None) -> int:
    where = surface.source or "surface"
    if faces is not None:
        if int(faces) < 2:
            raise SurfaceError(f"{where}: --faces must be at least 2 (got {faces})")
        return int(faces)
    length = default_edge_length_mm(surface) if edge_length_mm is None else float(edge_length_mm)
    if not np.isfinite(length) or length <= 0:
        raise SurfaceError(f"{where}: --edge-length must be a positive number of mm (got {edge_length_mm})")
    # Equilateral triangles of side l cover sqrt(3)/4 l^2 each.
    area = surface_area_mm2(surface) if area_mm2 is None else area_mm2
    return max(2, int(round(area / (np.sqrt(3) / 4 * length**2))))


# Boundary weight: how much more the outline's quadrics count than the interior's. Large
# enough that the outline is kept within a fraction of an edge, small enough that boundary
# vertices still collapse along it (preserveboundary=True would freeze them all: slivers).
_BOUNDARY_WEIGHT = 30.0
_RELAX_ITERATIONS = 8


def _qecd(v: np.ndarray, f: np.ndarray, target: int, area_mm2: float,
          relax_iterations: int = _RELAX_ITERATIONS, preserve_normal: bool = True,
          ) -> tuple[np.ndarray, np.ndarray, bool]:
    """QECD to ``target`` faces, then (when it keeps the disk) isotropic remeshing passes.

    The flag says whether the remeshed mesh was kept (False: the plain QECD result).
    ``preserve_normal=False`` is for the intermediate pass only: at ten times the final
    density no face turned by more than 60 degrees without the normal test (leaf, cap and
    saddle of 80k-150k faces), and skipping it saves a third of that pass; the final
    collapse keeps it on.
    """
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target), qualitythr=0.6, preserveboundary=False, boundaryweight=_BOUNDARY_WEIGHT,
        preservenormal=preserve_normal, preservetopology=True, optimalplacement=True, planarquadric=True,
        planarweight=0.002, qualityweight=False, autoclean=True)
    qecd = ms.current_mesh()
    out = (np.asarray(qecd.vertex_matrix(), dtype=np.float64), np.asarray(qecd.face_matrix(), dtype=np.int64))
    if relax_iterations <= 0:
        return (*out, False)
    # QECD leaves some short edges and thin triangles (unprintable beams); a few isotropic
    # remeshing passes at the same density even them out, projected back onto the input and
    # kept within a tenth of an edge of it. Boundary corners sharper than 60 degrees stay.
    length = float(np.sqrt(area_mm2 / (np.sqrt(3) / 4 * target)))
    ms.meshing_isotropic_explicit_remeshing(
        iterations=int(relax_iterations), adaptive=False, targetlen=pymeshlab.PureValue(length),
        featuredeg=60.0, checksurfdist=True, maxsurfdist=pymeshlab.PureValue(0.1 * length), reprojectflag=True)
    m = ms.current_mesh()
    relaxed = (np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64))
    try:
        check_open_disk(Surface(*relaxed))
    except SurfaceError:
        return (*out, False)  # the tidy pass must never cost the disk: keep the plain QECD result
    return (*relaxed, True)


def _boundary_polyline(surface: Surface) -> np.ndarray:
    """(k, 2, 3) segments of the boundary (one disk: one loop)."""
    loop = _Topology(surface.faces, len(surface.vertices)).boundary_loops()[0]
    p = surface.vertices[loop]
    return np.stack([p, np.roll(p, -1, axis=0)], axis=1)


def _points_to_segments(points: np.ndarray, segs: np.ndarray, chunk: int = 2048) -> np.ndarray:
    a, ab = segs[:, 0], segs[:, 1] - segs[:, 0]
    denom = np.maximum((ab * ab).sum(axis=1), 1e-300)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk, None, :]
        t = np.clip(((p - a) * ab).sum(axis=2) / denom, 0.0, 1.0)
        d = p - (a + t[..., None] * ab)
        out[s:s + chunk] = np.sqrt((d * d).sum(axis=2)).min(axis=1)
    return out


def outline_deviation_mm(original: Surface, decimated: Surface) -> float:
    """Symmetric Hausdorff distance between the two boundary polylines (vertices and midpoints)."""
    return _polyline_deviation(_boundary_polyline(original), _boundary_polyline(decimated))


def _polyline_deviation(s0: np.ndarray, s1: np.ndarray) -> float:
    p0 = np.vstack([s0[:, 0], s0.mean(axis=1)])
    p1 = np.vstack([s1[:, 0], s1.mean(axis=1)])
    return float(max(_points_to_segments(p0, s1).max(), _points_to_segments(p1, s0).max()))
