"""Reading a triangle mesh file into a :class:`~fourdmesh.mesh.surface.Surface` in millimetres."""

from __future__ import annotations

import numpy as np

from fourdmesh.errors import SurfaceError
from fourdmesh.mesh.surface import Surface
from fourdmesh.mesh.topology import check_arrays, Topology

UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
MESH_FORMATS = ("stl", "obj", "ply", "off", "glb")
# STEP, IGES and Rhino files are read by fourdmesh.mesh.cad (the optional [cad] extra).
FORMATS = MESH_FORMATS + ("step", "stp", "iges", "igs", "3dm")


def load_surface(path, units: str = "mm") -> Surface:
    """Read a triangle mesh (STL, OBJ, PLY, OFF, GLB) or a CAD surface (STEP, IGES, 3DM: see
    :mod:`fourdmesh.mesh.cad`) and convert it to millimetres.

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
    if ext not in MESH_FORMATS:
        from fourdmesh.mesh.cad import load_cad

        return _clean(*load_cad(p, units), str(p))
    arrays = _read_stl(p) if ext == "stl" else _read_obj(p) if ext == "obj" else None
    if arrays is None:
        try:
            loaded = trimesh.load(str(p), file_type=ext, process=False)
        except Exception as exc:  # trimesh raises many types for garbage input
            raise SurfaceError(f"{p}: cannot read it as {ext.upper()} ({type(exc).__name__}: {exc})") from None
        arrays = _mesh_arrays(loaded, p)
    vertices, faces = arrays
    return _clean(vertices * UNITS_TO_MM[units], faces, str(p))


# A printable 4DMesh part is tens to hundreds of mm across (the paper's largest, a chair, ~0.5 m, in pieces).
# Far outside these, the file is almost surely in other units than it was read in.
SMALLEST_DIAGONAL_MM = 1.0
LARGEST_DIAGONAL_MM = 100_000.0


def check_scale(vertices_mm: np.ndarray, source: str, units: str | None = None) -> None:
    """Refuse a surface to design whose size says its units are wrong, before any work is spent
    on it (a 1e30 mm mesh once ran 93 s into the pieces search). ``units``: those a mesh file was
    read in (None: a CAD file, which carries its own)."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    if len(v) == 0:
        return
    diagonal = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    if not np.isfinite(diagonal) or SMALLEST_DIAGONAL_MM <= diagonal <= LARGEST_DIAGONAL_MM:
        return  # NaN and infinity have their own message (check_arrays)
    size = "small" if diagonal < SMALLEST_DIAGONAL_MM else "large"
    fix = (f"is the file in other units than {units}? give --units mm|cm|m|in" if units
           else "are the model's units right? re-export it in mm")
    raise SurfaceError(f"{source}: the surface is {diagonal:.3g} mm across, too {size} for a printed part: {fix}")


_STL_RECORD = np.dtype([("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def _read_stl(p) -> tuple[np.ndarray, np.ndarray] | None:
    """STL as a triangle soup, read in C rather than trimesh's Python (None: let trimesh try).

    Binary STL is a fixed record layout (numpy reads it in place); ASCII STL is read by
    :func:`_read_ascii_stl` where its facets are laid out as usual, else by MeshLab's reader
    (4x faster than trimesh's on a 100k-face file). Anything odd (truncated, not really STL)
    returns None so that trimesh's reader gives the message.
    """
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(84)
    if size >= 84 and 84 + 50 * int(np.frombuffer(head[80:84], "<u4")[0]) == size:
        records = np.fromfile(p, dtype=_STL_RECORD, offset=84)
        if len(records) == 0:
            return None
        corners = records["corners"].astype(np.float64).reshape(-1, 3)
        return corners, np.arange(len(corners), dtype=np.int64).reshape(-1, 3)
    if not head.lstrip().lower().startswith(b"solid"):
        return None
    return _read_ascii_stl(p.read_bytes()) or _meshlab_stl(str(p))


def _read_ascii_stl(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """ASCII STL whose facets take the usual seven lines each (``facet normal``, ``outer loop``,
    three ``vertex``, ``endloop``, ``endfacet``), or None (MeshLab's reader takes the rest).

    Each corner is written out again by every triangle around it (six times on a closed mesh):
    equal lines are one vertex, so that a dict of the lines' bytes replaces five number parses
    in six, and numpy's C parser reads the distinct ones. The numbers are read as float64 (MeshLab
    reads float32, trimesh float64). A large file is read in two halves, split after a facet,
    the second on the other core (:class:`~fourdmesh.overlap.Background`); a corner in both is
    a vertex of each, which the loader's merge of coincident vertices makes one again, in the
    order and with the numbers a single pass gives. Where either half is not seven-line facets,
    the whole file is read again in one pass, which takes it or not as before.
    """
    cut = _halfway(data) if len(data) >= _HALVES_BYTES else None
    if cut is None:
        return _read_facets(data, 0, len(data), True, True)
    from fourdmesh.overlap import Background

    with Background(_read_facets, data, cut, len(data), False, True) as second:
        first = _read_facets(data, 0, cut, True, False)
        rest = second.result() if first is not None else None  # else the with block stops it
    if first is None or rest is None:  # an odd file, or an odd place to cut it: one pass decides
        return _read_facets(data, 0, len(data), True, True)
    return np.vstack([first[0], rest[0]]), np.vstack([first[1], rest[1] + len(first[0])])


# From this size an ASCII STL is read in two halves (a 100k-face file is about 29 MB).
_HALVES_BYTES = 4 << 20


def _halfway(data: bytes) -> int | None:
    """Where the line after the first ``endfacet`` past the middle starts (None: there is none)."""
    return _halfway_at(data, len(data) // 2)


def _halfway_at(data: bytes, mid: int) -> int | None:
    at = data.find(b"endfacet", mid)
    line_end = data.find(b"\n", at) if at >= 0 else -1
    return line_end + 1 if 0 <= line_end < len(data) - 1 else None


def _read_facets(data: bytes, lo: int, hi: int, first: bool, last: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """The facets of ``data[lo:hi]``, seven lines each (see :func:`_read_ascii_stl`), or None.

    ``first``: the part holds the file's start (a header may come before its first facet; else
    it must start with one). ``last``: it holds the end (lines after its last facet may close the
    solid; else nothing but the line break the part ends on)."""
    import itertools
    import warnings

    lines = (data if lo == 0 and hi == len(data) else data[lo:hi]).split(b"\n")
    start = next((i for i, line in enumerate(lines[:64]) if line.lstrip().startswith(b"facet")), None)
    if start is None or (start and not first):
        return None
    n = (len(lines) - start) // 7
    body = lines[start:start + 7 * n]
    tail = lines[start + 7 * n:]
    if n == 0 or any(b"facet" in line for line in tail) or (not last and tail != [b""]):
        return None  # an odd layout, or several solids: not seven lines a facet throughout
    before = b"\n".join(lines[:start])
    if b"vertex" in before or b"loop" in before:
        return None  # a corner or a loop before the first facet
    # Seven lines to every facet: the fixed rows exactly, the first a facet line with no corner.
    for row, words in ((1, [b"outer", b"loop"]), (5, [b"endloop"]), (6, [b"endfacet"])):
        lines_of_row = body[row::7]
        if lines_of_row.count(body[row]) == n:  # one spelling throughout, as exporters write it
            spellings = [body[row]]
        else:
            spellings = dict.fromkeys(lines_of_row)
        if any(line.split() != words for line in spellings):
            return None
    heads = b"\n".join(body[0::7])
    if heads.count(b"facet") != n or b"endfacet" in heads or b"vertex" in heads or b"loop" in heads:
        return None
    corner_lines = body[2::7] + body[3::7] + body[4::7]
    # One pass in C: each line's first position (a new line's own), the distinct lines in that order.
    index: dict[bytes, int] = {}
    first_at = np.fromiter(map(index.setdefault, corner_lines, itertools.count()), dtype=np.int64, count=3 * n)
    vertex_of = np.empty(3 * n, dtype=np.int64)
    vertex_of[np.fromiter(index.values(), dtype=np.int64, count=len(index))] = np.arange(len(index))
    corners = vertex_of[first_at]
    # Each distinct corner line "vertex x y z", nothing more or less: each begins with the word,
    # which is in the lines no more often than there are lines, and falls on every fourth word
    # of them all -- so that every line holds exactly four words.
    m, text = len(index), b"\n".join(index)
    words = text.split()
    if len(words) != 4 * m or text.count(b"vertex") != m or words[0::4].count(b"vertex") != m or \
            not all(map(_starts_with_vertex, index)):
        return None
    del words[0::4]
    try:
        with warnings.catch_warnings():  # numpy warns (or raises) where it meets text that is not a number
            warnings.simplefilter("ignore")
            v = np.fromstring(b" ".join(words), sep=" ")
    except ValueError:
        return None
    if len(v) != len(words) or not np.isfinite(v).all():
        return None
    return v.reshape(-1, 3), corners.reshape(3, n).T.copy()


def _starts_with_vertex(line: bytes) -> bool:
    return line.lstrip().startswith(b"vertex")


def _read_obj(p) -> tuple[np.ndarray, np.ndarray] | None:
    """A plain OBJ -- ``v x y z`` lines, then triangle ``f i j k`` lines, and comments -- read by
    numpy's C number parser (trimesh's reader is Python per line). Anything else (texture or
    normal indices, polygons, groups, negative or missing indices, a number that does not
    parse) returns None, and trimesh reads or refuses the file as before.

    A large file is read in two parts, its vertices here and its faces on the other core
    (:class:`~fourdmesh.overlap.Background`), cut at its first face line; where either part is
    not what a plain OBJ holds there, the whole file is read in one pass, which decides."""
    import re

    data = p.read_bytes()
    if b"#" in data:
        data = re.sub(rb"#[^\n]*", b"", data)
    cut = data.find(b"\nf") + 1 if len(data) >= _OBJ_PARTS_BYTES else 0
    if cut > 0:
        from fourdmesh.overlap import Background

        with Background(_obj_rows, data, cut, len(data), b"f", np.int64) as faces:
            v = _obj_rows(data, 0, cut, b"v", np.float64)
            f = faces.result() if v is not None else None  # else the with block stops it
        if v is not None and f is not None and len(v) >= 3 and f.min() >= 1 and f.max() <= len(v):
            return v, f - 1
    return _obj_one_pass(data)


# From this size an OBJ's vertices and faces are read apart (a 100k-face file is about 4 MB).
_OBJ_PARTS_BYTES = 1 << 20


def _obj_rows(data: bytes, lo: int, hi: int, word: bytes, dtype) -> np.ndarray | None:
    """``data[lo:hi]`` as rows of ``word a b c``, the three numbers of each (None: anything else)."""
    import warnings

    tok = data[lo:hi].split()
    n = len(tok) // 4
    if n < 1 or len(tok) != 4 * n or tok[0::4].count(word) != n:
        return None
    del tok[0::4]
    try:
        with warnings.catch_warnings():  # numpy warns (or raises) where it meets text that is not a number
            warnings.simplefilter("ignore")
            out = np.fromstring(b" ".join(tok), dtype=dtype, sep=" ")
    except ValueError:
        return None
    if len(out) != 3 * n or (dtype is np.float64 and not np.isfinite(out).all()):
        return None
    return out.reshape(-1, 3)


def _obj_one_pass(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    import warnings

    tok = data.split()
    n_v = tok.index(b"f") // 4 if b"f" in tok else 0
    n_f = len(tok) // 4 - n_v
    if n_v < 3 or n_f < 1 or len(tok) != 4 * (n_v + n_f) or tok[0:4 * n_v:4].count(b"v") != n_v or \
            tok[4 * n_v::4].count(b"f") != n_f:
        return None
    try:
        with warnings.catch_warnings():  # numpy warns (or raises) where it meets text that is not a number
            warnings.simplefilter("ignore")
            v = np.fromstring(b" ".join(tok[:4 * n_v]).replace(b"v", b" "), sep=" ")
            f = np.fromstring(b" ".join(tok[4 * n_v:]).replace(b"f", b" "), dtype=np.int64, sep=" ")
    except ValueError:
        return None
    if len(v) != 3 * n_v or len(f) != 3 * n_f or not np.isfinite(v).all() or f.min() < 1 or f.max() > n_v:
        return None
    return v.reshape(-1, 3), f.reshape(-1, 3) - 1


def _meshlab_stl(path: str) -> tuple[np.ndarray, np.ndarray] | None:
    import pymeshlab

    try:
        ms = pymeshlab.MeshSet()
        ms.load_new_mesh(path)
        m = ms.current_mesh()
    except Exception:  # pymeshlab.PyMeshLabException and its kin: trimesh words the refusal
        return None
    if m.face_number() == 0:
        return None
    return np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64)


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
    if len(faces) == 0:
        raise SurfaceError(f"{source}: the mesh is empty (no triangles)")
    check_arrays(source, vertices, faces)
    v, f = merge_vertices(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))
    f = _orient_consistently(f, len(v))
    return Surface(v, f, source)


def merge_vertices(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices equal to 8 decimals (as trimesh's merge_vertices) and drop unused ones.

    STL stores each triangle's corners separately (float32 rounding, so equal corners are
    bit-equal). A lexsort of the rounded rows is about twice as fast as trimesh's merge.
    """
    used = np.flatnonzero(np.bincount(f.ravel(), minlength=len(v)))  # np.unique (hashing) is 10x slower
    key = np.round(v[used], 8) + 0.0  # + 0.0: -0.0 and 0.0 are one vertex
    order = np.lexsort(key.T[::-1])
    ks = key[order]
    first = np.ones(len(ks), dtype=bool)
    first[1:] = (ks[1:] != ks[:-1]).any(axis=1)
    group = np.cumsum(first) - 1
    new_id = np.full(len(v), -1, dtype=np.int64)
    new_id[used[order]] = group
    return v[used[order[first]]], new_id[f]


def _orient_consistently(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Flip faces so that neighbours agree (BFS over edge-adjacency); leave non-manifold alone."""
    topo = Topology(faces, n_vertices)
    if topo.non_manifold_edges or topo.consistent:
        return faces
    import trimesh

    m = trimesh.Trimesh(np.zeros((n_vertices, 3)), faces, process=False, validate=False)
    trimesh.repair.fix_winding(m)
    return np.asarray(m.faces, dtype=np.int64)
