"""CAD surfaces in: STEP and IGES through gmsh (OpenCASCADE), Rhino .3dm through rhino3dm.

Both libraries are the optional extra ``[cad]`` (``pip install 'fourdmesh[cad]'``); without
it a CAD file is refused on one line that names the extra.

A CAD surface is meshed here, densely enough for decimation to choose the beams
(about :data:`TARGET_FACES` triangles), and handed back as a triangle list in millimetres: :func:`fourdmesh.mesh.io.load_surface`
then merges, orients and checks it like any mesh file.

Units: STEP and IGES files carry their length unit; OpenCASCADE converts what it reads to
millimetres (metre and inch files come out scaled). A .3dm file carries its model unit
system, converted here; only a unitless .3dm file takes ``--units``.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from fourdmesh.errors import SurfaceError

CAD_FORMATS = ("step", "stp", "iges", "igs", "3dm")
INSTALL = "pip install 'fourdmesh[cad]'"

# Beams are 25 mm or longer and a part has some hundred of them: 10,000 triangles put
# 8-10 triangle edges along each beam and on the outline between two joints (plenty for
# QECD to choose from), and gmsh meshes them in well under a second.
TARGET_FACES = 10_000
_DISK = "a 4DMesh design needs an open surface that is one disk"

# Rhino's model units, as millimetres per unit (the ones a part is drawn in).
_RHINO_UNIT_MM = {"Millimeters": 1.0, "Centimeters": 10.0, "Decimeters": 100.0, "Meters": 1000.0,
                  "Microns": 1e-3, "Inches": 25.4, "Feet": 304.8, "Yards": 914.4, "Mils": 0.0254}


def load_cad(path, units: str = "mm") -> tuple[np.ndarray, np.ndarray]:
    """(vertices in mm, triangles) of the surface in a STEP, IGES or .3dm file."""
    p = Path(path)
    ext = p.suffix.lower().lstrip(".")
    if ext == "3dm":
        return _load_3dm(p, units)
    if units != "mm":
        raise SurfaceError(f"{p}: a {ext.upper()} file carries its own length unit (read in mm); "
                           f"drop --units {units}")
    return _load_occ(p, ext)


def _need(module: str, ext: str, p: Path):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise SurfaceError(f"{p}: reading .{ext} files needs the optional extra [cad] ({module}); "
                           f"install it with: {INSTALL}") from None
    except OSError as exc:  # the wheel's own library needs system ones (gmsh: libGLU, libXcursor, libXft...)
        raise SurfaceError(f"{p}: {module} is installed but its library does not load ({exc}); install "
                           "the system libraries it names (e.g. apt-get install libglu1-mesa libxcursor1 "
                           "libxft2 libxinerama1)") from None


def element_size_mm(area_mm2: float) -> float:
    """Triangle side for about TARGET_FACES equilateral triangles on this area.

    A count, not a length: a part 100 m wide (a file in metres read as millimetres would
    be) must not become a billion triangles before the design refuses it as too large.
    """
    return float(np.sqrt(max(area_mm2, 1e-12) / (np.sqrt(3) / 4 * TARGET_FACES)))


@contextlib.contextmanager
def _quiet():
    """OpenCASCADE writes its transfer statistics to the C stdout/stderr: keep them off ours."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def _load_occ(p: Path, ext: str) -> tuple[np.ndarray, np.ndarray]:
    gmsh = _need("gmsh", ext, p)
    kind, article = ("STEP", "a") if ext in ("step", "stp") else ("IGES", "an")
    with _quiet():
        gmsh.initialize(readConfigFiles=False, interruptible=False)
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            # Faces that share an edge in the file share it in the mesh (one connected surface).
            gmsh.option.setNumber("Geometry.OCCSewFaces", 1)
            gmsh.model.add("cad")
            try:
                gmsh.model.occ.importShapes(str(p))
                gmsh.model.occ.synchronize()
            except Exception:  # gmsh raises a bare Exception("Could not read file ...")
                raise SurfaceError(f"{p}: cannot read it as {kind} (corrupt, truncated or not {article} {kind} "
                                   "file); export it again from the CAD program") from None
            faces = [tag for _, tag in gmsh.model.getEntities(2)]
            _check_occ_shape(gmsh, p, faces)
            area = sum(gmsh.model.occ.getMass(2, tag) for tag in faces)
            size = element_size_mm(area)
            gmsh.option.setNumber("Mesh.MeshSizeMin", 0.5 * size)
            gmsh.option.setNumber("Mesh.MeshSizeMax", size)
            gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 12)  # 12 triangles per turn on tight bends
            gmsh.option.setNumber("Mesh.Algorithm", 6)  # Frontal-Delaunay: well-shaped triangles
            try:
                gmsh.model.mesh.generate(2)
            except Exception as exc:
                raise SurfaceError(f"{p}: gmsh could not mesh the surface ({exc}); repair the surface in "
                                   "CAD or export it as an STL mesh") from None
            node_tags, xyz, _ = gmsh.model.mesh.getNodes()
            _, tri_nodes = gmsh.model.mesh.getElementsByType(2)  # 3-node triangles
        finally:
            gmsh.finalize()
    if len(tri_nodes) == 0:
        raise SurfaceError(f"{p}: gmsh made no triangles of its surface; export it as an STL mesh")
    index = np.full(int(node_tags.max()) + 1, -1, dtype=np.int64)
    index[node_tags.astype(np.int64)] = np.arange(len(node_tags))
    return np.asarray(xyz, dtype=np.float64).reshape(-1, 3), index[np.asarray(tri_nodes, dtype=np.int64)].reshape(-1, 3)


def _check_occ_shape(gmsh, p: Path, faces: list[int]) -> None:
    """Refuse, before meshing, what is not one open surface: solids, closed shells, no face, pieces."""
    solids = gmsh.model.getEntities(3)
    if solids:
        raise SurfaceError(f"{p}: it holds {len(solids)} solid (closed) bod{'y' if len(solids) == 1 else 'ies'}; "
                           f"{_DISK}: export the one face to design (a surface, not the solid)")
    if not faces:
        curves = len(gmsh.model.getEntities(1))
        what = f"only {curves} curves" if curves else "no geometry"
        raise SurfaceError(f"{p}: no surface in it ({what}); export the surface (a face) to design")
    uses = {f: [c for _, c in gmsh.model.getBoundary([(2, f)], oriented=False, combined=False)] for f in faces}
    count: dict[int, int] = {}
    for curves in uses.values():
        for c in curves:
            count[c] = count.get(c, 0) + 1
    if all(n >= 2 for n in count.values()):  # every edge joins two faces (or a face to itself: a seam)
        closes = "faces close" if len(faces) > 1 else "face closes"
        raise SurfaceError(f"{p}: its {len(faces)} {closes} up into a closed body (a solid's skin: no free "
                           f"edge); {_DISK}: export only the open surface")
    pieces = _face_groups(uses)
    if pieces > 1:
        raise SurfaceError(f"{p}: its {len(faces)} faces form {pieces} separate pieces (they share no "
                           f"edge); {_DISK}: join them into one surface in CAD")


def _face_groups(uses: dict[int, list[int]]) -> int:
    """Connected groups of faces, neighbours sharing a boundary curve (after sewing)."""
    parent = {f: f for f in uses}

    def root(f):
        while parent[f] != f:
            parent[f] = parent[parent[f]]
            f = parent[f]
        return f

    owner: dict[int, int] = {}
    for f, curves in uses.items():
        for curve in curves:
            if curve in owner:
                parent[root(f)] = root(owner[curve])
            else:
                owner[curve] = f
    return len({root(f) for f in uses})


# -- Rhino .3dm ----------------------------------------------------------------------

def _load_3dm(p: Path, units: str) -> tuple[np.ndarray, np.ndarray]:
    from fourdmesh.mesh.io import UNITS_TO_MM

    rhino3dm = _need("rhino3dm", "3dm", p)
    model = rhino3dm.File3dm.Read(str(p))
    if model is None:
        raise SurfaceError(f"{p}: cannot read it as a Rhino .3dm file (corrupt, truncated or not a 3dm file)")
    unit = model.Settings.ModelUnitSystem.name
    if unit in ("None", "Unset"):
        scale = UNITS_TO_MM[units]  # a unitless model: the user says what a unit is
    elif unit not in _RHINO_UNIT_MM:
        raise SurfaceError(f"{p}: model units '{unit}' are not a length fourdmesh can convert; "
                           "set the model units in Rhino (e.g. millimeters)")
    elif units != "mm":
        raise SurfaceError(f"{p}: the file carries its own units ({unit.lower()}, read in mm); drop --units {units}")
    else:
        scale = _RHINO_UNIT_MM[unit]
    pieces = [piece for obj in model.Objects for piece in _rhino_pieces(rhino3dm, obj.Geometry, p)]
    if not pieces:
        raise SurfaceError(f"{p}: no mesh or surface in it (only curves, points or annotations); "
                           "add the surface to design")
    vertices, faces, offset = [], [], 0
    for v, f in pieces:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.vstack(vertices) * scale, np.vstack(faces)


def _rhino_pieces(rhino3dm, geo, p: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Triangles of one Rhino object: a mesh, a stored render mesh, or an untrimmed surface."""
    if isinstance(geo, rhino3dm.Mesh):
        return [_rhino_mesh(geo)]
    if isinstance(geo, rhino3dm.Extrusion):
        mesh = geo.GetMesh(rhino3dm.MeshType.Any)
        if mesh is not None:
            return [_rhino_mesh(mesh)]
        geo = geo.ToBrep(True)
    if isinstance(geo, rhino3dm.Brep):
        out = []
        for i in range(len(geo.Faces)):
            face = geo.Faces[i]
            mesh = face.GetMesh(rhino3dm.MeshType.Any)
            if mesh is not None:
                out.append(_rhino_mesh(mesh))
            elif geo.IsSurface:  # one untrimmed face: its surface is the whole face
                out.append(_grid_surface(face.UnderlyingSurface()))
            else:
                raise SurfaceError(
                    f"{p}: face {i + 1} of {len(geo.Faces)} of a polysurface is a trimmed NURBS surface without a "
                    "stored render mesh, and rhino3dm cannot mesh trimmed surfaces; save the file from Rhino "
                    "with its render meshes, or export the surface as STEP or STL")
        return out
    if isinstance(geo, rhino3dm.Surface):  # NurbsSurface, PlaneSurface, RevSurface: untrimmed
        return [_grid_surface(geo)]
    if type(geo).__name__ == "SubD":
        raise SurfaceError(f"{p}: it holds a SubD object; convert it to NURBS (ToNURBS) or a mesh in Rhino")
    return []  # curves, points, annotations: not a surface


def _rhino_mesh(mesh) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([_xyz(mesh.Vertices[i]) for i in range(len(mesh.Vertices))], dtype=np.float64).reshape(-1, 3)
    quads = np.array([tuple(mesh.Faces[i]) for i in range(len(mesh.Faces))], dtype=np.int64).reshape(-1, 4)
    tri = quads[:, 2] == quads[:, 3]  # Rhino stores a triangle as a quad with its last corner repeated
    f = np.vstack([quads[tri, :3], quads[~tri][:, [0, 1, 2]], quads[~tri][:, [0, 2, 3]]])
    return v, f


def _xyz(point) -> tuple[float, float, float]:
    return point.X, point.Y, point.Z


def _grid_surface(srf) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate an untrimmed surface on a parameter grid of about TARGET_FACES triangles.

    rhino3dm has no mesher, but it evaluates NURBS exactly (``PointAt``). The grid is spaced
    by arc length measured on a coarse pre-sample, so that its cells are nearly square;
    points that coincide (a pole, a closed seam) are merged and the triangles that collapse
    there dropped, so a closed surface is refused by the disk check as what it is.
    """
    from fourdmesh.mesh.io import merge_vertices

    du, dv = srf.Domain(0), srf.Domain(1)

    def sample(nu, nv):
        us, vs = np.linspace(du.T0, du.T1, nu), np.linspace(dv.T0, dv.T1, nv)
        pts = np.array([[_xyz(srf.PointAt(u, v)) for u in us] for v in vs], dtype=np.float64)
        return pts  # (nv, nu, 3)

    coarse = sample(9, 9)
    len_u = float(np.linalg.norm(np.diff(coarse, axis=1), axis=2).sum(axis=1).max())
    len_v = float(np.linalg.norm(np.diff(coarse, axis=0), axis=2).sum(axis=0).max())
    len_u, len_v = max(len_u, 1e-9), max(len_v, 1e-9)
    nu = int(np.clip(round(np.sqrt(TARGET_FACES / 2 * len_u / len_v)), 2, 1000)) + 1
    nv = int(np.clip(round(TARGET_FACES / 2 / (nu - 1)), 2, 1000)) + 1
    pts = sample(nu, nv).reshape(-1, 3)
    ids = np.arange(nu * nv).reshape(nv, nu)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, 1:].ravel(), ids[1:, :-1].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    v, f = merge_vertices(pts, faces)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    return v, f[keep]
