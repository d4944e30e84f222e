"""Reading a triangle mesh file into a :class:`~fourdmesh.surface.Surface` in millimetres."""

from __future__ import annotations

import numpy as np

from fourdmesh.errors import SurfaceError
from fourdmesh.mesh_topology import _check_arrays, _Topology

UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
FORMATS = ("stl", "obj", "ply", "off", "glb")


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


def _clean(vertices: np.ndarray, faces: np.ndarray, source: str) -> Surface:
    """Merge coincident vertices, drop unused ones, orient faces consistently."""
    import trimesh

    from fourdmesh.surface import Surface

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
