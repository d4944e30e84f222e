"""Stage 1-2: samples, loading, the open-disk check and decimation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from fourdmesh.mesh import samples
from fourdmesh.errors import SurfaceError, UserError
from fourdmesh.mesh.decimation import decimate, default_edge_length_mm, mesh_quality, outline_deviation_mm
from fourdmesh.mesh.io import load_surface
from fourdmesh.mesh.surface import Surface
from fourdmesh.mesh.topology import Topology, check_open_disk

DATA = Path(__file__).parent / "data"
BAD = DATA / "bad"

ALL_SAMPLES = {
    "cap": lambda: samples.spherical_cap(100.0, 0.8, 10),
    "dome": lambda: samples.dome(80.0, 25.0, 10),
    "saddle": lambda: samples.saddle(120.0, 20.0, 10),
    "plane": lambda: samples.plane(100.0, 8),
    "cylinder": lambda: samples.cylinder_patch(80.0, 1.5, 120.0, 8),
    "leaf": samples.leaf_lampshade,
}


def _boundary_vertex_count(s: Surface) -> int:
    return len(np.unique(Topology(s.faces, len(s.vertices)).boundary_edges))


def _signed_area_z(s: Surface) -> np.ndarray:
    v, f = s.vertices, s.faces
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2]


# -- samples ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(ALL_SAMPLES))
def test_samples_are_open_disks_facing_up(name):
    s = ALL_SAMPLES[name]()
    check_open_disk(s)
    assert s.vertices.dtype == np.float64 and s.faces.dtype == np.int64
    assert (_signed_area_z(s) > 0).all(), "faces must be counter-clockwise seen from +z"
    assert len(s.vertices) < 2000, "defaults stay small"


def test_spherical_cap_lies_on_its_sphere_up_to_its_half_angle():
    s = samples.spherical_cap(100.0, 0.7, 8)
    centre = np.array([0.0, 0.0, -100.0])
    np.testing.assert_allclose(np.linalg.norm(s.vertices - centre, axis=1), 100.0, rtol=1e-12)
    polar = np.arccos(np.clip((s.vertices - centre)[:, 2] / 100.0, -1, 1))
    assert polar.max() == pytest.approx(0.7)
    assert len(s.faces) == 6 * 8**2


def test_saddle_has_negative_curvature_and_the_requested_height():
    s = samples.saddle(120.0, 20.0, 12)
    assert np.ptp(s.vertices[:, 0]) == pytest.approx(120.0)
    assert s.vertices[:, 2].max() == pytest.approx(20.0)
    assert s.vertices[:, 2].min() == pytest.approx(-20.0)


def test_leaf_lampshade_is_about_300_by_150_mm_and_irregular():
    s = samples.leaf_lampshade()
    ext = np.ptp(s.vertices, axis=0)
    assert ext[0] == pytest.approx(300.0, rel=0.02)
    assert ext[1] == pytest.approx(150.0, rel=0.05)
    assert 10.0 < ext[2] < 60.0  # gently curved
    q = mesh_quality(s)
    assert q.max_edge_length_mm > 2.5 * q.min_edge_length_mm, "CAD-like irregular triangles"
    assert q.min_angle_deg > 5.0  # irregular, not broken


def test_surface_refuses_quads_rather_than_reshaping_them():
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        Surface(np.zeros((4, 3)), np.array([[0, 1, 2, 3]] * 3))
    assert Surface(np.zeros((0, 3)), []).faces.shape == (0, 3)


# -- loading ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["bunny_patch.stl", "bunny_back.stl", "cow_flank.obj"])
def test_real_open_surfaces_load_as_one_disk(name):
    s = load_surface(DATA / name)
    check_open_disk(s)
    assert s.source.endswith(name)
    assert (DATA / name).stat().st_size < 500_000


def test_stl_soup_vertices_are_merged():
    raw = trimesh.load(DATA / "bunny_patch.stl", process=False)
    assert len(raw.vertices) == 3 * len(raw.faces)  # an STL stores every corner
    s = load_surface(DATA / "bunny_patch.stl")
    topo = Topology(s.faces, len(s.vertices))
    assert len(s.vertices) < len(raw.vertices) / 2
    assert topo.euler_characteristic == 1


@pytest.mark.parametrize("units, factor", [("mm", 1.0), ("cm", 10.0), ("m", 1000.0), ("in", 25.4)])
def test_units_convert_to_mm(units, factor):
    s = load_surface(DATA / "cow_flank.obj", units)
    ref = load_surface(DATA / "cow_flank.obj")
    np.testing.assert_allclose(s.vertices, ref.vertices * factor)


def test_unknown_units_are_refused():
    with pytest.raises(SurfaceError, match="unknown units 'ft'"):
        load_surface(DATA / "cow_flank.obj", "ft")


@pytest.mark.parametrize("ext", ["stl", "obj", "ply", "off", "glb"])
def test_every_format_round_trips(tmp_path, ext):
    s = samples.dome(60.0, 15.0, 6)
    path = tmp_path / f"dome.{ext}"
    trimesh.Trimesh(s.vertices, s.faces, process=False).export(path)
    back = load_surface(path)
    check_open_disk(back)
    assert len(back.vertices) == len(s.vertices) and len(back.faces) == len(s.faces)
    np.testing.assert_allclose(np.sort(back.vertices, axis=0), np.sort(s.vertices, axis=0), atol=1e-4)


def test_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(SurfaceError, match="no such file"):
        load_surface(tmp_path / "nope.stl")
    (tmp_path / "x.dwg").write_text("AC1032")
    with pytest.raises(SurfaceError, match=r"unsupported format '.dwg'; use one of .stl.*\.step.*\.3dm"):
        load_surface(tmp_path / "x.dwg")


# -- the bad-input corpus --------------------------------------------------------------------

BAD_CASES = {
    "closed.stl": "forms an enclosure",
    "holed.obj": "1 interior hole(s)",
    "band.stl": "periodic frame: it is a band",
    "pieces.ply": "2 separate pieces",
    "empty.stl": "the file is empty",
    "garbage.stl": "no triangle mesh could be read",
    "garbage.obj": "no triangle mesh could be read",
    "nan.obj": "NaN or infinite coordinates",
    "nonmanifold.obj": "non-manifold edges",
    "bowtie.off": "non-manifold vertices",
    "degenerate.stl": "degenerate (zero-area) triangles",
    "pointcloud.ply": "point cloud",
    # CAD files (tests/data/make_cad_files.py); read through the [cad] extra
    "empty.step": "the file is empty",
    "garbage.step": "cannot read it as STEP",
    "garbage.iges": "cannot read it as IGES",
    "garbage.3dm": "cannot read it as a Rhino .3dm file",
    "solid.step": "its 6 faces close up into a closed body",
    "shell.iges": "its 1 face closes up into a closed body",
    "pieces.step": "its 2 faces form 2 separate pieces",
    "trimmed.3dm": "trimmed NURBS surface without a stored render mesh",
}
_NEEDS = {"step": "gmsh", "iges": "gmsh", "3dm": "rhino3dm"}


@pytest.mark.parametrize("name", sorted(BAD_CASES))
def test_bad_input_is_refused_with_one_line(name):
    ext = name.rsplit(".", 1)[1]
    if ext in _NEEDS and name != "empty.step":  # an empty file is refused before any reader
        pytest.importorskip(_NEEDS[ext])
    with pytest.raises(SurfaceError) as err:
        check_open_disk(load_surface(BAD / name))
    msg = str(err.value)
    assert BAD_CASES[name] in msg
    assert "\n" not in msg and msg.startswith(str(BAD / name))
    assert isinstance(err.value, UserError) and err.value.exit_code == 2


def test_the_corpus_is_complete():
    assert sorted(p.name for p in BAD.iterdir()) == sorted(BAD_CASES)


def test_band_and_holed_plate_are_told_apart():
    # Both are annuli (two loops, Euler characteristic 0); only geometry separates them.
    band = samples.cylinder_patch(40.0, 2 * np.pi, 80.0, 12)  # seam not welded: weld it
    v, f = band.vertices, band.faces
    n = 13
    idx = np.arange(len(v)).reshape(n, n)
    remap = np.arange(len(v))
    remap[idx[-1]] = idx[0]
    welded = Surface(v, remap[f], "welded")
    used = np.unique(welded.faces)
    lut = np.full(len(v), -1)
    lut[used] = np.arange(len(used))
    welded = Surface(v[used], lut[welded.faces], "welded")
    with pytest.raises(SurfaceError, match="Euler characteristic 0"):
        check_open_disk(welded)
    with pytest.raises(SurfaceError, match="interior hole"):
        check_open_disk(load_surface(BAD / "holed.obj"))


def test_arrays_are_checked_too():
    s = samples.plane(50.0, 3)
    v = s.vertices.copy()
    v[2, 1] = np.inf
    with pytest.raises(SurfaceError, match="NaN or infinite"):
        check_open_disk(Surface(v, s.faces, "inf"))
    with pytest.raises(SurfaceError, match="do not exist"):
        check_open_disk(Surface(s.vertices, s.faces + 1, "shifted"))
    with pytest.raises(SurfaceError, match="belong to no triangle"):
        check_open_disk(Surface(np.vstack([s.vertices, [0, 0, 9]]), s.faces, "extra"))
    with pytest.raises(SurfaceError, match="empty"):
        check_open_disk(Surface(np.zeros((0, 3)), np.zeros((0, 3), int), "nothing"))


def test_inconsistent_winding_is_refused_by_the_check_but_repaired_on_load(tmp_path):
    s = samples.plane(50.0, 3)
    f = s.faces.copy()
    f[::3] = f[::3, ::-1]
    with pytest.raises(SurfaceError, match="oriented consistently"):
        check_open_disk(Surface(s.vertices, f, "mixed"))
    path = tmp_path / "mixed.obj"
    trimesh.Trimesh(s.vertices, f, process=False).export(path)
    check_open_disk(load_surface(path))


def test_moebius_strip_is_refused():
    n, w = 24, 10.0
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rows = []
    for s_ in (-1.0, 1.0):
        r = 40.0 + s_ * w * np.cos(t / 2)
        rows.append(np.column_stack([r * np.cos(t), r * np.sin(t), s_ * w * np.sin(t / 2)]))
    v = np.vstack(rows)
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b = i, n + i
        c, d = (j, n + j) if j else (n + 0, 0)  # the half twist swaps the sides at the seam
        faces += [(a, c, b), (b, c, d)]
    with pytest.raises(SurfaceError, match="Moebius|oriented"):
        check_open_disk(Surface(v, np.array(faces), "moebius"))


# -- decimation ------------------------------------------------------------------------------


def test_default_edge_length_is_a_few_centimetres_for_the_lampshade():
    assert 20.0 < default_edge_length_mm(samples.leaf_lampshade()) < 40.0
    assert default_edge_length_mm(samples.plane(30.0, 3)) == 25.0  # never unprintably short


def test_decimate_to_edge_length_keeps_one_disk_and_its_outline():
    cap = samples.spherical_cap(100.0, 0.8, 30)
    out, info = decimate(cap, edge_length_mm=20.0)
    check_open_disk(out)
    assert info.faces_before == len(cap.faces) == 5400
    assert info.faces_after == len(out.faces)
    assert 0.75 * info.target_faces < info.faces_after < 1.3 * info.target_faces
    assert info.quality.mean_edge_length_mm == pytest.approx(20.0, rel=0.2)
    assert info.quality.min_angle_deg > 20.0
    assert info.outline_deviation_mm < 0.15 * 20.0
    # Not frozen: boundary vertices were collapsed too (preserveboundary would keep all 180).
    assert _boundary_vertex_count(out) < 0.3 * _boundary_vertex_count(cap)


def test_decimate_to_a_face_count():
    out, info = decimate(samples.saddle(120.0, 20.0, 30), faces=200)
    check_open_disk(out)
    assert 150 <= info.faces_after <= 260
    assert info.edge_length_target_mm is None


def test_decimate_the_real_meshes_and_the_demo():
    for s in (load_surface(DATA / "bunny_patch.stl"), load_surface(DATA / "cow_flank.obj"),
              samples.leaf_lampshade()):
        out, info = decimate(s)
        check_open_disk(out)
        assert info.faces_after < info.faces_before
        assert info.quality.min_edge_length_mm > 3.0
        assert info.outline_deviation_mm < 0.5 * default_edge_length_mm(s)


def test_decimate_never_refines_and_refuses_bad_targets():
    s = samples.plane(100.0, 2)
    out, info = decimate(s, edge_length_mm=5.0)
    assert out is s and info.faces_after == info.faces_before == 8
    assert info.outline_deviation_mm == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(SurfaceError, match="--faces"):
        decimate(s, faces=1)
    with pytest.raises(SurfaceError, match="--edge-length"):
        decimate(s, edge_length_mm=-3.0)
    with pytest.raises(SurfaceError, match="enclosure"):
        decimate(load_surface(BAD / "closed.stl"))


def test_outline_deviation_measures_a_known_offset():
    a = samples.plane(100.0, 4)
    b = Surface(a.vertices * np.array([1.02, 1.0, 1.0]), a.faces)  # outline moved 1 mm at x = +-50
    assert outline_deviation_mm(a, a) == pytest.approx(0.0, abs=1e-12)
    assert outline_deviation_mm(a, b) == pytest.approx(1.0, rel=1e-9)


def test_dense_input_goes_through_a_reused_intermediate_mesh():
    from fourdmesh.mesh.decimation import prepare_decimation

    cap = samples.spherical_cap(100.0, 0.8, 60)  # 21,600 faces
    prepared = prepare_decimation(cap)
    out1, info1 = decimate(cap, edge_length_mm=25.0, prepared=prepared)
    assert 3600 <= info1.intermediate_faces <= 4400
    mid = prepared.mid
    out2, info2 = decimate(cap, edge_length_mm=35.0, prepared=prepared)
    assert prepared.mid is mid  # reused, not recomputed
    for out, info in ((out1, info1), (out2, info2)):
        check_open_disk(out)
        assert info.outline_deviation_mm < 0.15 * info.edge_length_target_mm
        assert info.quality.min_angle_deg > 20.0
    # A call without `prepared` starts afresh; one prepared for another surface is refused.
    moved = Surface(cap.vertices * 1.1, cap.faces, "scaled")
    _, info3 = decimate(moved, edge_length_mm=25.0)
    assert info3.faces_after > info1.faces_after  # 1.21x the area at the same edge length
    assert prepared.mid is mid
    with pytest.raises(ValueError, match="another surface"):
        decimate(moved, edge_length_mm=25.0, prepared=prepared)


@pytest.mark.parametrize("make", [
    lambda: samples.plane(100.0, 125),                       # square plate: four corners to keep
    lambda: samples.leaf_lampshade(spacing_mm=1.3),          # irregular, pointed ends
    lambda: samples.saddle(120.0, 20.0, 125),
], ids=["plate", "leaf", "saddle"])
def test_fast_first_collapse_keeps_the_outline_and_the_disk(make):
    from fourdmesh.mesh.decimation import _fast_collapse

    s = make()
    assert len(s.faces) > 24_000  # dense enough that decimate takes the fast pass first
    v, f = _fast_collapse(s, 6000)
    fast = Surface(v, f)
    check_open_disk(fast)
    assert len(f) < 0.5 * len(s.faces)  # it really collapsed (the fallback returns the input)
    # The fence keeps the outline where it was: corners included (without it: 1.5-2.4 mm off).
    assert outline_deviation_mm(s, fast) < 0.2
    out, info = decimate(s, edge_length_mm=25.0)
    assert info.intermediate_faces is not None
    check_open_disk(out)
    assert info.quality.min_angle_deg > 20.0
    assert info.outline_deviation_mm < 0.1 * 25.0


def _same_triangles(a: Surface, v: np.ndarray, f: np.ndarray, tol: float) -> None:
    """Every triangle of ``a`` is one of (v, f) within ``tol`` (vertex order ignored)."""
    from scipy.spatial import cKDTree

    d, idx = cKDTree(v).query(a.vertices)
    assert d.max() < tol
    assert len(a.faces) == len(f)
    ours = np.sort(idx[a.faces], axis=1)
    theirs = np.sort(f, axis=1)
    assert np.array_equal(np.unique(ours, axis=0), np.unique(theirs, axis=0))


@pytest.mark.parametrize("ascii_stl", [False, True], ids=["binary", "ascii"])
@pytest.mark.parametrize("make", [
    lambda: samples.leaf_lampshade(spacing_mm=6.0),
    lambda: samples.saddle(120.0, 20.0, 17),
    lambda: samples.dome(80.0, 25.0, 13),
], ids=["leaf", "saddle", "dome"])
def test_stl_reader_agrees_with_trimesh(tmp_path, make, ascii_stl):
    s = make()
    path = tmp_path / "part.stl"
    m = trimesh.Trimesh(s.vertices * 1.37 + 0.123, s.faces, process=False)
    m.export(path, file_type="stl_ascii" if ascii_stl else "stl")
    ours = load_surface(path)
    ref = trimesh.load(path, process=False)
    ref.merge_vertices()
    # float32: binary STL stores it; MeshLab's ASCII reader parses into it.
    _same_triangles(ours, np.asarray(ref.vertices), np.asarray(ref.faces), tol=1e-4)
    check_open_disk(ours)


def test_odd_stl_files_fall_back_to_trimesh_or_one_line(tmp_path):
    s = samples.plane(100.0, 6)
    path = tmp_path / "plate.stl"
    trimesh.Trimesh(s.vertices, s.faces, process=False).export(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.stl"
    cut.write_bytes(data[:-20])  # truncated binary: the record count no longer matches the size
    with pytest.raises(SurfaceError) as err:
        load_surface(cut)
    assert str(err.value).startswith(str(cut)) and "\n" not in str(err.value)
    fake = tmp_path / "fake.stl"
    fake.write_bytes(b"solid nothing\n this is not a facet list\nendsolid\n")
    with pytest.raises(SurfaceError, match="fake.stl"):
        load_surface(fake)
    # A binary STL whose 80-byte header starts with "solid" (some exporters write that) is binary.
    tricky = tmp_path / "tricky.stl"
    tricky.write_bytes(b"solid exported by a CAD tool".ljust(80, b" ") + data[80:])
    assert len(load_surface(tricky).faces) == len(s.faces)
    inches = load_surface(path, units="in")
    assert np.ptp(inches.vertices[:, 0]) == pytest.approx(100.0 * 25.4, rel=1e-6)


def test_short_edges_are_collapsed_only_when_that_improves_the_mesh():
    from fourdmesh.mesh.decimation import _collapse_short_edges
    from fourdmesh.mesh.outline import min_angle_rad

    plate = samples.plane(100.0, 4)  # 25 mm grid, corners at (+-50, +-50)
    v = plate.vertices.copy()
    nxt = int(np.argmin(np.linalg.norm(v - [-25.0, -50.0, 0.0], axis=1)))
    v[nxt] = [-47.0, -50.0, 0.0]  # a boundary vertex 3 mm from the corner: a sliver beside it
    before = min_angle_rad(v, plate.faces)
    v2, f2, n = _collapse_short_edges(v, plate.faces, 0.3 * 25.0)
    assert n >= 1
    check_open_disk(Surface(v2, f2))
    assert min_angle_rad(v2, f2) > before
    assert np.linalg.norm(v2 - [-50.0, -50.0, 0.0], axis=1).min() < 1e-12  # the corner stayed put
    lengths = np.linalg.norm(np.diff(v2[Topology(f2, len(v2)).edges], axis=1)[:, 0], axis=1)
    assert lengths.min() > 0.3 * 25.0
    # Nothing shorter than the limit: the mesh comes back as it was, the same arrays.
    v3, f3, n3 = _collapse_short_edges(plate.vertices, plate.faces, 0.3 * 25.0)
    assert n3 == 0 and v3 is plate.vertices and f3 is plate.faces


def test_every_mesh_name_is_imported_from_the_module_that_defines_it():
    # surface.py used to re-export decimation/io/topology names; a caller importing through a
    # module that merely imports a name ties itself to that module's imports, not its job.
    import ast
    import re

    root = Path(__file__).parent.parent
    defined: dict[str, set[str]] = {}
    for mod in (root / "fourdmesh" / "mesh").glob("*.py"):
        names = set()
        for node in ast.parse(mod.read_text()).body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                    names |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
        defined[mod.stem] = names
    assert defined["surface"] >= {"Surface"} and "load_surface" not in defined["surface"]
    wrong = []
    importing = re.compile(r"^\s*from\s+[\w.]*mesh\.\w+\s+import", re.M)  # the files worth parsing
    for path in [*(root / "fourdmesh").rglob("*.py"), *(root / "tests").rglob("*.py")]:
        text = path.read_text()
        if not importing.search(text):
            continue
        for node in ast.walk(ast.parse(text)):
            if not isinstance(node, ast.ImportFrom) or not node.module:
                continue
            parts = node.module.split(".")
            if len(parts) >= 2 and parts[-2] == "mesh" and parts[-1] in defined \
                    and (node.level or parts[0] == "fourdmesh"):
                wrong += [f"{path.relative_to(root)}:{node.lineno} {a.name} from {node.module}"
                          for a in node.names if a.name not in defined[parts[-1]]]
    assert not wrong, wrong
