"""Regenerate the mesh files in tests/data/ (run from the repository root; the files are committed).

    python tests/data/make_test_meshes.py [path/to/pymeshlab/tests/sample_meshes]

Real open surfaces: patches cut from pymeshlab's sample scans (the Stanford bunny and the
cow shipped with pymeshlab's tests), scaled to millimetres: bunny_patch.stl and
cow_flank.obj curve strongly (conformal edge stretch up to 1.8 and 1.5), bunny_back.stl
gently (1.12). The bad-input corpus in bad/:
each file breaks exactly one requirement of an open disk.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent
BAD = HERE / "bad"


def _patch(mesh: trimesh.Trimesh, axis: int, radius_frac: float, size_mm: float) -> trimesh.Trimesh:
    """The largest connected piece of the faces within a ball around the extreme vertex."""
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    centre = mesh.vertices[np.argmax(mesh.vertices[:, axis])]
    near = np.linalg.norm(mesh.triangles_center - centre, axis=1) < radius_frac * mesh.extents.max()
    sub = mesh.submesh([np.flatnonzero(near)], append=True)
    piece = max(sub.split(only_watertight=False), key=lambda p: len(p.faces))
    piece.apply_translation(-piece.bounds.mean(axis=0))
    piece.apply_scale(size_mm / piece.extents.max())
    return piece


def real_surfaces(sample_dir: Path) -> None:
    bunny = trimesh.load(sample_dir / "bunny10k_textured.obj", force="mesh")
    _patch(bunny, 2, 0.3, 200.0).export(HERE / "bunny_patch.stl")
    # A gentle one: its conformal map stretches edges by at most ~1.12, within what the
    # shrinkage method can pull back (the patches above stretch by 1.5-1.8).
    bunny = trimesh.load(sample_dir / "bunny10k_textured.obj", force="mesh")
    _patch(bunny, 2, 0.12, 200.0).export(HERE / "bunny_back.stl")
    cow = trimesh.load(sample_dir / "cow.obj", force="mesh")
    _patch(cow, 0, 0.22, 250.0).export(HERE / "cow_flank.obj")


def _grid(n: int, size: float = 100.0):
    u = np.linspace(0, size, n + 1)
    x, y = np.meshgrid(u, u, indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    idx = np.arange(v.shape[0]).reshape(n + 1, n + 1)
    f = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            f += [(a, b, c), (a, c, d)]
    return v, np.array(f)


def bad_corpus() -> None:
    BAD.mkdir(exist_ok=True)
    trimesh.creation.icosphere(subdivisions=2, radius=50.0).export(BAD / "closed.stl")

    v, f = _grid(6)
    cells = f.reshape(6, 6, 2, 3)
    keep = np.ones((6, 6), bool)
    keep[2:4, 2:4] = False  # a square hole in the middle
    trimesh.Trimesh(v, cells[keep].reshape(-1, 3), process=False).export(BAD / "holed.obj")

    tube = trimesh.creation.cylinder(radius=40.0, height=80.0, sections=24)
    up = tube.face_normals[:, 2]
    band = tube.submesh([np.flatnonzero(np.abs(up) < 0.5)], append=True)  # side wall only
    band.export(BAD / "band.stl")

    v, f = _grid(3)
    v2 = v + [200.0, 0.0, 0.0]
    trimesh.Trimesh(np.vstack([v, v2]), np.vstack([f, f + len(v)]), process=False).export(BAD / "pieces.ply")

    (BAD / "empty.stl").write_bytes(b"")
    (BAD / "garbage.stl").write_bytes(np.random.default_rng(3).integers(0, 256, 300, dtype=np.uint8).tobytes())
    (BAD / "garbage.obj").write_text("this is not a mesh\n{ \"json\": true }\n")

    v, f = _grid(3)
    lines = [f"v {x:g} {y:g} {z:g}" for x, y, z in v]
    lines[5] = "v nan 0 0"
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    (BAD / "nan.obj").write_text("\n".join(lines) + "\n")

    # A fin: three triangles on one edge.
    fin_v = [(0, 0, 0), (10, 0, 0), (5, 8, 0), (5, -8, 0), (5, 0, 8)]
    fin_f = [(0, 1, 2), (1, 0, 3), (0, 1, 4)]
    (BAD / "nonmanifold.obj").write_text(
        "".join(f"v {x} {y} {z}\n" for x, y, z in fin_v) + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in fin_f))

    # Two triangles touching at one vertex (a bow-tie): one piece, non-manifold vertex.
    bow_v = [(0, 0, 0), (10, 5, 0), (10, -5, 0), (-10, 5, 0), (-10, -5, 0)]
    bow_f = [(0, 2, 1), (0, 3, 4)]
    (BAD / "bowtie.off").write_text(
        f"OFF\n{len(bow_v)} {len(bow_f)} 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in bow_v)
        + "".join(f"3 {a} {b} {c}\n" for a, b, c in bow_f))

    # An STL soup with one triangle whose corners coincide after merging (zero area).
    v, f = _grid(3)
    tri = v[f].copy()
    tri[4, 2] = tri[4, 1]
    trimesh.Trimesh(tri.reshape(-1, 3), np.arange(len(tri) * 3).reshape(-1, 3), process=False).export(
        BAD / "degenerate.stl")

    pts = np.random.default_rng(4).uniform(0, 100, (200, 3))
    trimesh.PointCloud(pts).export(BAD / "pointcloud.ply")


if __name__ == "__main__":
    import pymeshlab

    default = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes"
    real_surfaces(Path(sys.argv[1]) if len(sys.argv) > 1 else default)
    bad_corpus()
