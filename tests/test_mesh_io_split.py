"""A large ASCII STL is read as two halves (one in a child process): the same surface as the whole file."""

from __future__ import annotations

import os

import numpy as np
import pytest

from fourdmesh.mesh import io, samples
from fourdmesh.overlap import can_fork


def _ascii_stl(path, surface, name="part"):
    v, f = surface.vertices, surface.faces
    rows = []
    for a, b, c in v[f]:
        n = np.cross(b - a, c - a)
        n = (n / (np.linalg.norm(n) or 1.0)).tolist()
        a, b, c = a.tolist(), b.tolist(), c.tolist()
        rows.append(f"facet normal {n[0]!r} {n[1]!r} {n[2]!r}\n outer loop\n"
                    + "".join(f"  vertex {p[0]!r} {p[1]!r} {p[2]!r}\n" for p in (a, b, c))
                    + " endloop\nendfacet\n")
    path.write_text(f"solid {name}\n" + "".join(rows) + f"endsolid {name}\n")
    return path


def _whole(path, monkeypatch):
    monkeypatch.setattr(io, "_SPLIT_BYTES", 1 << 60)
    try:
        return io.load_surface(path)
    finally:
        monkeypatch.undo()


@pytest.mark.skipif(not can_fork(), reason="the split read needs a second process")
@pytest.mark.parametrize("make", [lambda: samples.spherical_cap(60.0, 0.9, 20), lambda: samples.saddle(80.0, 15.0, 18),
                                  lambda: samples.leaf_lampshade()])
def test_split_read_gives_the_surface_of_the_whole_file(tmp_path, monkeypatch, make):
    path = _ascii_stl(tmp_path / "part.stl", make())
    whole = _whole(path, monkeypatch)
    calls = []
    real = io._read_ascii_stl_halves
    monkeypatch.setattr(io, "_read_ascii_stl_halves", lambda p: calls.append(real(p)) or calls[-1])
    monkeypatch.setattr(io, "_SPLIT_BYTES", 1)
    cwd = os.getcwd()
    split = io.load_surface(path)
    assert calls and calls[0] is not None and os.getcwd() == cwd  # it was read in halves
    assert np.array_equal(split.vertices, whole.vertices) and np.array_equal(split.faces, whole.faces)
    assert len(split.faces) == len(make().faces)


def test_files_it_cannot_cut_cleanly_are_read_whole(tmp_path, monkeypatch):
    a = samples.plane(n=6)
    b = samples.plane(n=6)
    b.vertices = b.vertices + [0.0, 0.0, 50.0]
    one = _ascii_stl(tmp_path / "one.stl", a).read_text()
    two = _ascii_stl(tmp_path / "two.stl", b, name="other").read_text()
    path = tmp_path / "two_solids.stl"
    path.write_text(one + two)  # the middle is in the second solid: the halves would not be one solid each
    monkeypatch.setattr(io, "_SPLIT_BYTES", 1)
    assert io._read_ascii_stl_halves(path) is None
    assert len(io.load_surface(path).faces) == len(a.faces) + len(b.faces)
