"""mesh.io's plain-OBJ reader against trimesh's (the reader it stands in for): the same Surface on
varied files, None (trimesh reads it) on anything it does not take, the same one-line refusals."""

from __future__ import annotations

import numpy as np
import pytest

from fourdmesh.errors import SurfaceError
from fourdmesh.mesh import io, samples


def _both(path, monkeypatch):
    fast = io.load_surface(path)
    with monkeypatch.context() as m:
        m.setattr(io, "_read_obj", lambda p: None)  # the trimesh path, as before the reader
        slow = io.load_surface(path)
    return fast, slow


def _obj_text(v, f, rng, tabs: bool = False) -> str:
    """OBJ text in one of several spellings (exponents, comments, blank lines; tabs, CRLF and
    comments after a vertex with ``tabs``)."""
    style = int(rng.integers(4))
    fmt = ["{:.8f}", "{:.6e}", "{!r}", "{:.3f}"][style]
    sep = "\t" if tabs else " "
    rows = ["# written by a test", ""] if style != 3 else []
    rows += [f"v{sep}" + sep.join(fmt.format(float(x)) for x in p) + (" # a vertex" if tabs else "") for p in v]
    rows += ([""] if style == 0 else []) + [f"f{sep}" + sep.join(str(int(i) + 1) for i in t) for t in f]
    return ("\r\n" if tabs else "\n").join(rows) + "\n"


def _in_parts(monkeypatch, parts: bool) -> list:
    """Every OBJ read in two parts (as a large one is), if ``parts``; the one-pass reads it made."""
    passes = []
    if parts:
        one_pass = io._obj_one_pass
        monkeypatch.setattr(io, "_OBJ_PARTS_BYTES", 0)
        monkeypatch.setattr(io, "_obj_one_pass", lambda data: passes.append(1) or one_pass(data))
    return passes


@pytest.mark.parametrize("parts", [False, True], ids=["one-pass", "parts"])
@pytest.mark.parametrize("seed", range(6))
def test_a_plain_obj_reads_as_trimesh_reads_it(seed, parts, tmp_path, monkeypatch):
    passes = _in_parts(monkeypatch, parts)
    rng = np.random.default_rng(seed)
    s = [samples.saddle(100.0, 15.0, 8), samples.spherical_cap(n=12), samples.leaf_lampshade()][seed % 3]
    v = s.vertices + rng.normal(0.0, 0.01, s.vertices.shape)
    order = rng.permutation(len(v))  # vertices in any order, one unused
    v = np.vstack([v[order], [[1e3, 1e3, 1e3]]])
    f = np.argsort(order)[s.faces]
    path = tmp_path / "part.obj"
    path.write_text(_obj_text(v, f, rng))
    assert io._read_obj(path) is not None  # the fast reader took it
    assert not passes  # in two parts, not again in one pass
    fast, slow = _both(path, monkeypatch)
    assert np.array_equal(fast.vertices, slow.vertices) and np.array_equal(fast.faces, slow.faces)
    assert len(fast.faces) == len(s.faces)


@pytest.mark.parametrize("text", [
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 2/1 4/1 3/1\n",   # texture indices
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 4 3\n",                          # a quad
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf -4 -3 -2\nf -3 -1 -2\n",             # relative indices
    "o part\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n",           # an object name
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nv 1 1 0\nf 2 4 3\n",                   # vertices after faces
    "v 0 0 0 1\nv 1 0 0 1\nv 0 1 0 1\nv 1 1 0 1\nf 1 2 3\nf 2 4 3\n",           # a w coordinate
])
@pytest.mark.parametrize("parts", [False, True], ids=["one-pass", "parts"])
def test_what_the_plain_reader_does_not_take_goes_to_trimesh(text, parts, tmp_path, monkeypatch):
    _in_parts(monkeypatch, parts)
    path = tmp_path / "part.obj"
    path.write_text(text)
    assert io._read_obj(path) is None
    fast, slow = _both(path, monkeypatch)
    assert np.array_equal(fast.vertices, slow.vertices) and np.array_equal(fast.faces, slow.faces)


@pytest.mark.parametrize("text", [
    "v 0 0 0\nv 1 0 nan\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n",
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",
    "v 0 0 0\nv 1 0 x\nv 0 1 0\nf 1 2 3\n",
    "v 0 0 0\nv 1 0 0\nv 0 1 0\n",
    "v 0 0 0\nv 10 0 0\nv 20 0 0\nv 0 10 0\nf 1 2 3\nf 1 2 4\n",
])
@pytest.mark.parametrize("parts", [False, True], ids=["one-pass", "parts"])
def test_a_bad_obj_is_refused_with_the_same_line(text, parts, tmp_path, monkeypatch):
    _in_parts(monkeypatch, parts)
    path = tmp_path / "bad.obj"
    path.write_text(text)
    messages = []
    for reader in (io._read_obj, lambda p: None):
        with monkeypatch.context() as m:
            m.setattr(io, "_read_obj", reader)
            try:
                s = io.load_surface(path)
                from fourdmesh.mesh.topology import check_open_disk

                check_open_disk(s)
                messages.append(None)
            except SurfaceError as exc:
                messages.append(str(exc))
    assert messages[0] == messages[1]


def test_tabs_crlf_and_trailing_comments_read_as_plain_text(tmp_path):
    """trimesh refuses these ("no triangle mesh", or a number it cannot read); the plain reader takes them."""
    rng = np.random.default_rng(7)
    s = samples.saddle(100.0, 15.0, 8)
    a, b = tmp_path / "tabs.obj", tmp_path / "spaces.obj"
    a.write_text(_obj_text(s.vertices, s.faces, np.random.default_rng(1), tabs=True))
    b.write_text(_obj_text(s.vertices, s.faces, np.random.default_rng(1)))
    sa, sb = io.load_surface(a), io.load_surface(b)
    assert np.array_equal(sa.vertices, sb.vertices) and np.array_equal(sa.faces, sb.faces)
    assert rng is not None and len(sa.faces) == len(s.faces)


# -- ASCII STL ----------------------------------------------------------------------------------


def _stl_text(v, f, rng, *, indent: str = "  ", newline: str = "\n", name: str = "part") -> str:
    """ASCII STL as exporters write it: one of several number spellings, indented or not."""
    fmt = ["{:.8f}", "{:.6e}", "{!r}", "{:.3f}"][int(rng.integers(4))]
    rows = [f"solid {name}"]
    for t in f:
        a, b, c = v[t]
        nrm = np.cross(b - a, c - a)
        nrm = nrm / (np.linalg.norm(nrm) or 1.0)
        rows.append(f"{indent}facet normal " + " ".join(fmt.format(float(x)) for x in nrm))
        rows.append(f"{indent * 2}outer loop")
        rows += [f"{indent * 3}vertex " + " ".join(fmt.format(float(x)) for x in p) for p in (a, b, c)]
        rows += [f"{indent * 2}endloop", f"{indent}endfacet"]
    rows.append(f"endsolid {name}")
    return newline.join(rows) + newline


def _stl_both(path, monkeypatch):
    fast = io.load_surface(path)
    with monkeypatch.context() as m:
        m.setattr(io, "_read_stl", lambda p: None)  # trimesh's reader, independent of both of ours
        slow = io.load_surface(path)
    return fast, slow


@pytest.mark.parametrize("halves", [False, True], ids=["one-pass", "halves"])
@pytest.mark.parametrize("seed", range(6))
def test_an_ascii_stl_reads_as_trimesh_reads_it(seed, halves, tmp_path, monkeypatch):
    if halves:  # every file read in two halves, as a large one is (the second on the other core)
        monkeypatch.setattr(io, "_HALVES_BYTES", 0)
    rng = np.random.default_rng(seed)
    s = [samples.saddle(100.0, 15.0, 8), samples.spherical_cap(n=12), samples.leaf_lampshade()][seed % 3]
    v = s.vertices + rng.normal(0.0, 0.01, s.vertices.shape)
    indent, newline = [("  ", "\n"), ("", "\n"), ("\t", "\r\n"), (" ", "\n")][seed % 4]
    path = tmp_path / "part.stl"
    path.write_text(_stl_text(v, s.faces, rng, indent=indent, newline=newline), newline="")
    assert io._read_ascii_stl(path.read_bytes()) is not None  # the fast reader took it
    fast, slow = _stl_both(path, monkeypatch)
    assert np.array_equal(fast.vertices, slow.vertices) and np.array_equal(fast.faces, slow.faces)
    assert len(fast.faces) == len(s.faces) and len(fast.vertices) == len(s.vertices)


def test_a_file_read_in_halves_is_the_file_read_in_one_pass(tmp_path, monkeypatch):
    """Every place the halves could meet: the same surface as one pass, vertices, order and faces."""
    rng = np.random.default_rng(5)
    s = samples.spherical_cap(n=9)
    text = _stl_text(s.vertices + rng.normal(0.0, 0.01, s.vertices.shape), s.faces, rng)
    data = text.encode()
    path = tmp_path / "cap.stl"
    path.write_bytes(data)
    one = io.load_surface(path)
    monkeypatch.setattr(io, "_HALVES_BYTES", 0)
    halfway, read, cuts, whole = io._halfway_at, io._read_facets, set(), []

    def spy(d, lo, hi, *flags):  # in this process only: the second half may be read in a child
        whole.append((lo, hi) == (0, len(d)))
        return read(d, lo, hi, *flags)

    monkeypatch.setattr(io, "_read_facets", spy)
    # Where the middle falls moves the cut from facet to facet, up to after the last one (a second
    # half with no facet, which the one pass then reads).
    for mid in np.linspace(0, len(data) - 1, 40).astype(int).tolist():
        monkeypatch.setattr(io, "_halfway", lambda d, mid=mid: halfway(d, mid))
        cuts.add(halfway(data, mid))
        whole.clear()
        two = io.load_surface(path)
        assert np.array_equal(one.vertices, two.vertices) and np.array_equal(one.faces, two.faces)
        if mid < len(data) * 0.95:
            assert not any(whole), mid  # read in halves, not again in one pass
    assert len(cuts) >= 35


def test_indents_that_change_from_facet_to_facet_are_taken(tmp_path, monkeypatch):
    rng = np.random.default_rng(11)
    s = samples.spherical_cap(n=10)
    rows = _stl_text(s.vertices, s.faces, rng).split("\n")
    text = "\n".join(" " * int(rng.integers(0, 4)) + row.strip() for row in rows)
    path = tmp_path / "indents.stl"
    path.write_text(text)
    assert io._read_ascii_stl(path.read_bytes()) is not None
    fast, slow = _stl_both(path, monkeypatch)
    assert np.array_equal(fast.vertices, slow.vertices) and np.array_equal(fast.faces, slow.faces)


def test_trimesh_s_own_ascii_export_is_taken_and_matches_meshlab_to_float32(tmp_path, monkeypatch):
    import trimesh

    s = samples.spherical_cap(n=20)
    path = tmp_path / "cap.stl"
    trimesh.Trimesh(s.vertices, s.faces, process=False).export(path, file_type="stl_ascii")
    assert io._read_ascii_stl(path.read_bytes()) is not None
    fast = io.load_surface(path)
    with monkeypatch.context() as m:
        m.setattr(io, "_read_ascii_stl", lambda data: None)  # MeshLab's reader (float32), as before
        meshlab = io.load_surface(path)
    assert np.array_equal(fast.faces, meshlab.faces)
    assert np.allclose(fast.vertices, meshlab.vertices, rtol=0, atol=1e-5)


def _two_solids(v, f, rng):
    half = len(f) // 2
    return _stl_text(v, f[:half], rng, name="a") + _stl_text(v, f[half:], rng, name="b")


@pytest.mark.parametrize("make", [
    _two_solids,                                                                    # two solids in one file
    lambda v, f, rng: _stl_text(v, f, rng).replace("outer loop\n", "", 1),         # a facet of six lines
    lambda v, f, rng: _stl_text(v, f, rng).replace("vertex 0", "vertex 0 0", 1),   # a corner of four numbers
    lambda v, f, rng: _stl_text(v, f, rng).upper(),                                # keywords in capitals
    # two bad corners whose words add up to two good ones: "vertex 0 0", "0 vertex 10 0 0"
    lambda v, f, rng: _stl_text(v, f, rng).replace("000\n      vertex ", "000\n      0 vertex ", 1).replace(
        " 0.000\n      0 vertex", "\n      0 vertex", 1),
    lambda v, f, rng: _stl_text(v, f, rng).replace("solid part\n", "solid part\n  vertex 1 2 3\n", 1),  # a corner before
    lambda v, f, rng: _stl_text(v, f, rng).replace("endloop\n", "endloop 7\n", 1),      # a word after endloop
    lambda v, f, rng: _stl_text(v, f, rng).replace("facet normal", "facet vertex", 1),   # a facet line with a corner
], ids=["two-solids", "six-line-facet", "four-numbers", "capitals", "words-that-cancel", "corner-before-facets",
        "endloop-and-a-word", "facet-line-with-vertex"])
@pytest.mark.parametrize("halves", [False, True], ids=["one-pass", "halves"])
def test_what_the_ascii_reader_does_not_take_goes_to_the_other_readers(make, halves, tmp_path, monkeypatch):
    """None from the fast reader; the file then reads (or is refused) exactly as it was before it."""
    if halves:
        monkeypatch.setattr(io, "_HALVES_BYTES", 0)
    rng = np.random.default_rng(3)
    s = samples.saddle(100.0, 15.0, 6)
    text = make(np.round(s.vertices, 3), s.faces, rng)
    path = tmp_path / "odd.stl"
    path.write_text(text)
    assert io._read_ascii_stl(path.read_bytes()) is None

    def load(p):
        try:
            return io.load_surface(p)
        except SurfaceError as exc:
            return str(exc)

    now = load(path)
    with monkeypatch.context() as m:
        m.setattr(io, "_read_ascii_stl", lambda data: None)
        before = load(path)
    if isinstance(now, str) or isinstance(before, str):
        assert now == before
    else:
        assert np.array_equal(now.vertices, before.vertices) and np.array_equal(now.faces, before.faces)
