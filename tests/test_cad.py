"""CAD input: STEP and IGES through gmsh, Rhino .3dm through rhino3dm (the [cad] extra).

The CAD files are written here, with gmsh and rhino3dm, from a surface known in closed
form (a bicubic Bezier patch), so that what comes out can be checked against it: extents,
points on the surface, area; files in metres and inches must come out in millimetres.
"""

from __future__ import annotations

import functools
import importlib
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fourdmesh import cli
from fourdmesh.errors import SurfaceError
from fourdmesh.mesh.decimation import surface_area_mm2
from fourdmesh.mesh.io import load_surface
from fourdmesh.mesh.topology import check_open_disk


def _loads(module: str) -> bool:
    try:
        importlib.import_module(module)
    except (ImportError, OSError):  # OSError: gmsh's library without its system libraries
        return False
    return True


HAVE_GMSH = _loads("gmsh")
HAVE_RHINO = _loads("rhino3dm")
needs_gmsh = pytest.mark.skipif(not HAVE_GMSH, reason="the [cad] extra (gmsh) is not installed")
needs_rhino = pytest.mark.skipif(not HAVE_RHINO, reason="the [cad] extra (rhino3dm) is not installed")

W, H = 240.0, 180.0  # mm
# Heights of the 4 x 4 control net (mm): a saddle with a tilt, doubly curved everywhere.
Z = np.array([[30.0, 8.0, -4.0, 12.0],
              [6.0, -6.0, -10.0, -2.0],
              [-2.0, -10.0, -6.0, 6.0],
              [14.0, -4.0, 8.0, 34.0]])  # Z[j, i]: row j along y, column i along x


def _bernstein(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)[..., None]
    k = np.arange(4)
    return np.array([1, 3, 3, 1]) * t**k * (1 - t) ** (3 - k)


def bezier_z(x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
    """Height of the patch over (x, y): equally spaced control x, y make x(u) = W u, y(v) = H v."""
    bu, bv = _bernstein(np.asarray(x_mm) / W), _bernstein(np.asarray(y_mm) / H)
    return np.einsum("...i,ji,...j->...", bu, Z, bv)


@functools.lru_cache(maxsize=1)
def bezier_area(n: int = 300) -> float:
    """Area of the patch by a midpoint rule on the exact height field (independent of any mesher)."""
    x = (np.arange(n) + 0.5) / n * W
    y = (np.arange(n) + 0.5) / n * H
    X, Y = np.meshgrid(x, y)
    h = 1e-4
    zx = (bezier_z(X + h, Y) - bezier_z(X - h, Y)) / (2 * h)
    zy = (bezier_z(X, Y + h) - bezier_z(X, Y - h)) / (2 * h)
    return float(np.sqrt(1 + zx**2 + zy**2).sum() * (W / n) * (H / n))


def write_occ(path: Path, scale: float = 1.0) -> Path:
    """The Bezier patch as one B-spline face, written by gmsh (OpenCASCADE) as STEP or IGES.

    ``scale`` divides the coordinates: 1/1000 for a file in metres, 1/25.4 for inches (the
    unit itself is then written into the file by :func:`set_step_unit` / :func:`set_iges_unit`).
    """
    import gmsh

    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("bezier")
        tags = [gmsh.model.occ.addPoint(i * W / 3 * scale, j * H / 3 * scale, Z[j, i] * scale)
                for j in range(4) for i in range(4)]
        gmsh.model.occ.addBSplineSurface(tags, 4)
        gmsh.model.occ.synchronize()
        gmsh.write(str(path))
    finally:
        gmsh.finalize()
    return path


def set_step_unit(path: Path, unit: str) -> None:
    text = path.read_text()
    mm = "SI_UNIT(.MILLI.,.METRE.)"
    assert mm in text
    if unit == "m":
        text = text.replace(mm, "SI_UNIT($,.METRE.)")
    else:  # inch: a conversion-based unit of 25.4 mm, as CAD programs write it
        text = text.replace(f"( LENGTH_UNIT() NAMED_UNIT(*) {mm} )",
                            "( CONVERSION_BASED_UNIT('INCH',#9001) LENGTH_UNIT() NAMED_UNIT(#9002) )")
        extra = ("#9001 = LENGTH_MEASURE_WITH_UNIT(LENGTH_MEASURE(25.4),#9003);\n"
                 "#9002 = DIMENSIONAL_EXPONENTS(1.,0.,0.,0.,0.,0.,0.);\n"
                 f"#9003 = ( LENGTH_UNIT() NAMED_UNIT(*) {mm} );\n")
        head, tail = text.rsplit("ENDSEC;", 1)
        text = head + extra + "ENDSEC;" + tail
    path.write_text(text)


def set_iges_unit(path: Path, unit: str) -> None:
    """Global section fields 14-15 (unit flag, unit name) in the fixed 72-column layout."""
    flag, name = {"in": ("1", "4HINCH"), "m": ("6", "1HM")}[unit]
    lines = path.read_text().split("\n")
    for k, line in enumerate(lines):
        if line[72:73] == "G" and ",1.,2,2HMM," in line:
            body = line[:72].replace(",1.,2,2HMM,", f",1.,{flag},{name},").rstrip()
            assert len(body) <= 72
            lines[k] = body.ljust(72) + line[72:]
            break
    else:
        raise AssertionError("no millimetre unit field in the IGES global section")
    path.write_text("\n".join(lines))


def _check_is_the_patch(s, tol_mm: float = 0.05) -> None:
    check_open_disk(s)
    ext = np.ptp(s.vertices, axis=0)
    assert ext[0] == pytest.approx(W, rel=1e-4) and ext[1] == pytest.approx(H, rel=1e-4)
    # Every mesh node lies on the exact surface (not merely near the control net).
    off = np.abs(s.vertices[:, 2] - bezier_z(s.vertices[:, 0], s.vertices[:, 1]))
    assert off.max() < tol_mm
    assert surface_area_mm2(s) == pytest.approx(bezier_area(), rel=5e-3)
    assert 4_000 <= len(s.faces) <= 40_000  # dense enough for decimation, not wastefully so


@needs_gmsh
@pytest.mark.parametrize("ext, unit", [("step", "m"), ("step", "in"), ("iges", "mm"), ("iges", "in")])
def test_step_and_iges_are_read_in_millimetres(tmp_path, ext, unit):
    scale = {"mm": 1.0, "m": 1e-3, "in": 1 / 25.4}[unit]
    path = write_occ(tmp_path / f"patch.{ext}", scale)
    if unit != "mm":
        (set_step_unit if ext == "step" else set_iges_unit)(path, unit)
    _check_is_the_patch(load_surface(path))


def _design(*jobs: tuple[Path, Path]) -> list[dict]:
    """`fourdmesh design FILE -o OUT` for each job, the processes run side by side."""
    # A fixed beam length (one density, not the search) keeps the test short; the path is the same.
    procs = [subprocess.Popen([sys.executable, "-m", "fourdmesh", "design", str(path), "-o", str(out),
                               "--edge-length", "40", "--no-simulate"],  # the prediction is tested elsewhere
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for path, out in jobs]
    reports = []
    for proc, (_, out) in zip(procs, jobs):
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        gcode = (out / "pattern.gcode").read_text()
        assert sum(line.startswith(("G1 ", "G0 ")) for line in gcode.splitlines()) > 100
        reports.append(json.loads((out / "report.json").read_text()))
    return reports


@needs_gmsh
def test_design_a_step_in_inches_end_to_end(tmp_path):
    """`fourdmesh design part.step`: the file says inches, the pattern comes out the part's size in mm."""
    step = write_occ(tmp_path / "part.step", 1 / 25.4)
    set_step_unit(step, "in")
    (rep,) = _design((step, tmp_path / "out"))
    assert rep["title"].startswith("part (") and rep["surface"].endswith("part.step")
    # A flat pattern of the 240 x 180 mm patch: the size of the part, not 25.4x smaller.
    flat = sorted([rep["size_mm"]["x"], rep["size_mm"]["y"]])
    assert 0.9 * H < flat[0] < 1.5 * H and 0.9 * W < flat[1] < 1.5 * W, flat


@needs_gmsh
def test_cad_units_are_the_files_own(tmp_path):
    path = write_occ(tmp_path / "patch.step")
    with pytest.raises(SurfaceError, match="carries its own length unit.*drop --units in"):
        load_surface(path, units="in")


@pytest.mark.parametrize("name, module", [("part.step", "gmsh"), ("part.igs", "gmsh"), ("part.3dm", "rhino3dm")])
def test_without_the_extra_one_line_names_it(tmp_path, monkeypatch, capsys, name, module):
    path = tmp_path / name
    path.write_text("any content: the reader is missing before the file is opened\n")
    monkeypatch.setitem(sys.modules, module, None)  # as if not installed: import raises ImportError
    rc = cli.main(["design", str(path), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert f"optional extra [cad] ({module})" in err and "pip install 'fourdmesh[cad]'" in err
    assert not (tmp_path / "out").exists()


# -- Rhino .3dm ------------------------------------------------------------------------

def _rhino_patch(rhino3dm, scale: float = 1.0):
    srf = rhino3dm.NurbsSurface.Create(3, False, 4, 4, 4, 4)
    srf.KnotsU.CreateUniformKnots(1.0)
    srf.KnotsV.CreateUniformKnots(1.0)
    for i in range(4):
        for j in range(4):
            srf.Points[i, j] = rhino3dm.Point4d(i * W / 3 * scale, j * H / 3 * scale, Z[j, i] * scale, 1.0)
    return srf


@needs_rhino
@pytest.mark.parametrize("unit, scale, as_brep", [("Millimeters", 1.0, False), ("Inches", 1 / 25.4, False),
                                                  ("Meters", 1e-3, True)])
def test_3dm_nurbs_surface_is_evaluated_on_a_grid(tmp_path, unit, scale, as_brep):
    import rhino3dm

    model = rhino3dm.File3dm()
    model.Settings.ModelUnitSystem = getattr(rhino3dm.UnitSystem, unit)
    srf = _rhino_patch(rhino3dm, scale)
    if as_brep:
        model.Objects.AddBrep(rhino3dm.Brep.CreateFromSurface(srf))  # one untrimmed face
    else:
        model.Objects.AddSurface(srf)
    path = tmp_path / "patch.3dm"
    assert model.Write(str(path), 7)
    s = load_surface(path)
    _check_is_the_patch(s, tol_mm=1e-6)  # grid points are exact evaluations


@needs_rhino
def test_3dm_mesh_object_and_unitless_file(tmp_path):
    import rhino3dm

    from fourdmesh.mesh import samples

    ref = samples.saddle(120.0, 20.0, 9)
    model = rhino3dm.File3dm()
    model.Settings.ModelUnitSystem = rhino3dm.UnitSystem.Centimeters
    mesh = rhino3dm.Mesh()
    for x, y, z in ref.vertices / 10.0:
        mesh.Vertices.Add(float(x), float(y), float(z))
    f = ref.faces
    for a, b, c in f[: len(f) // 2]:
        mesh.Faces.AddFace(int(a), int(b), int(c))
    rest = f[len(f) // 2:]
    for a, b, c in rest:  # the other half as degenerate quads, the way Rhino stores triangles
        mesh.Faces.AddFace(int(a), int(b), int(c), int(c))
    model.Objects.AddMesh(mesh)
    path = tmp_path / "saddle.3dm"
    assert model.Write(str(path), 7)
    s = load_surface(path)
    check_open_disk(s)
    assert len(s.faces) == len(ref.faces)
    np.testing.assert_allclose(np.sort(s.vertices, axis=0), np.sort(ref.vertices, axis=0), atol=1e-4)
    assert surface_area_mm2(s) == pytest.approx(surface_area_mm2(ref), rel=1e-6)
    with pytest.raises(SurfaceError, match="carries its own units"):
        load_surface(path, units="in")
    model.Settings.ModelUnitSystem = rhino3dm.UnitSystem.None_ if hasattr(rhino3dm.UnitSystem, "None_") \
        else getattr(rhino3dm.UnitSystem, "None")
    unitless = tmp_path / "unitless.3dm"
    assert model.Write(str(unitless), 7)
    cm = load_surface(unitless, units="cm")
    np.testing.assert_allclose(np.ptp(cm.vertices, axis=0), np.ptp(ref.vertices, axis=0), rtol=1e-6)


# rhino3dm 8.x frees a mesh given to BrepFace.SetMesh twice at interpreter exit (a segfault
# after the file is written): the file is written in a child process that leaves by os._exit.
_WRITE_RENDER_MESH = textwrap.dedent("""
    import os, sys
    import rhino3dm as r
    outline = r.Circle(r.Point3d(0, 0, 0), 50.0).ToNurbsCurve()
    brep = r.Brep.CreateTrimmedPlane(r.Plane.WorldXY(), outline)  # trimmed: only its mesh can be read
    mesh = r.Mesh()
    import math
    mesh.Vertices.Add(0.0, 0.0, 0.0)
    for k in range(24):
        mesh.Vertices.Add(50 * math.cos(2 * math.pi * k / 24), 50 * math.sin(2 * math.pi * k / 24), 0.0)
    for k in range(24):
        mesh.Faces.AddFace(0, 1 + k, 1 + (k + 1) % 24)
    brep.Faces[0].SetMesh(mesh, r.MeshType.Render)
    model = r.File3dm()
    model.Objects.AddBrep(brep)
    ok = model.Write(sys.argv[1], 7)
    sys.stdout.flush()
    os._exit(0 if ok else 1)
""")


@needs_rhino
def test_3dm_trimmed_face_uses_its_stored_render_mesh(tmp_path):
    path = tmp_path / "disc.3dm"
    subprocess.run([sys.executable, "-c", _WRITE_RENDER_MESH, str(path)], check=True, timeout=60)
    s = load_surface(path)
    check_open_disk(s)
    assert len(s.faces) == 24
    assert np.ptp(s.vertices[:, 0]) == pytest.approx(100.0, rel=1e-6)


@needs_gmsh
def test_faces_that_share_edges_are_one_surface(tmp_path):
    """A surface exported as two patches meeting along an edge is sewn into one disk."""
    import gmsh

    path = tmp_path / "two_patches.step"
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        occ = gmsh.model.occ
        for x0 in (0.0, W / 2):  # the shared edge x = W/2 is straight and flat in both patches
            tags = [occ.addPoint(x0 + i * W / 6, j * H / 3, 0.0 if i in (0, 3) else 12.0 * np.sin(i + j))
                    for j in range(4) for i in range(4)]
            occ.addBSplineSurface(tags, 4)
        occ.synchronize()
        gmsh.write(str(path))
    finally:
        gmsh.finalize()
    s = load_surface(path)
    check_open_disk(s)  # one piece, one boundary loop: no seam left open between the patches
    np.testing.assert_allclose(np.ptp(s.vertices, axis=0)[:2], [W, H], rtol=1e-4)


@needs_rhino
@pytest.mark.parametrize("shape, message", [("cylinder", "it is a band"), ("sphere", "forms an enclosure")])
def test_3dm_closed_nurbs_surfaces_are_refused_as_what_they_are(tmp_path, shape, message):
    """The grid's seam and poles are welded, so a closed surface is refused, not cut open by accident."""
    import rhino3dm

    if shape == "cylinder":
        srf = rhino3dm.NurbsSurface.CreateFromCylinder(
            rhino3dm.Cylinder(rhino3dm.Circle(rhino3dm.Point3d(0, 0, 0), 40.0), 80.0))
    else:
        srf = rhino3dm.NurbsSurface.CreateFromSphere(rhino3dm.Sphere(rhino3dm.Point3d(0, 0, 0), 50.0))
    model = rhino3dm.File3dm()
    model.Objects.AddSurface(srf)
    path = tmp_path / f"{shape}.3dm"
    assert model.Write(str(path), 7)
    with pytest.raises(SurfaceError, match=message):
        check_open_disk(load_surface(path))
