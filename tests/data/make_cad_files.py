"""Regenerate the CAD files of the bad-input corpus in tests/data/bad/ (the files are committed).

    python tests/data/make_cad_files.py      # needs the [cad] extra (gmsh, rhino3dm)

Each file breaks one requirement of a CAD surface fourdmesh can design: readable, not
empty, an open surface rather than a solid, one piece, not a closed shell.
"""

from __future__ import annotations

from pathlib import Path

import gmsh
import numpy as np
import rhino3dm

BAD = Path(__file__).resolve().parent / "bad"


def _write(name: str, build) -> None:
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add(name)
        build(gmsh.model.occ)
        gmsh.model.occ.synchronize()
        gmsh.write(str(BAD / name))
    finally:
        gmsh.finalize()


def _shell(occ) -> None:
    sphere = occ.addSphere(0, 0, 0, 50.0)
    occ.synchronize()
    occ.remove([(3, sphere)])  # keep its surface: a closed shell, no volume


def main() -> None:
    BAD.mkdir(exist_ok=True)
    _write("solid.step", lambda occ: occ.addBox(0, 0, 0, 100, 60, 20))
    _write("pieces.step", lambda occ: (occ.addRectangle(0, 0, 0, 100, 60), occ.addRectangle(200, 0, 0, 100, 60)))
    _write("shell.iges", _shell)
    (BAD / "empty.step").write_bytes(b"")
    (BAD / "garbage.step").write_text("ISO-10303-21;\nHEADER;\nthis is not STEP at all\n")
    (BAD / "garbage.iges").write_bytes(np.random.default_rng(5).integers(32, 127, 400, dtype=np.uint8).tobytes())
    (BAD / "garbage.3dm").write_bytes(b"3D Geometry File Format " + bytes(200))
    model = rhino3dm.File3dm()  # a trimmed planar face and no render mesh: rhino3dm cannot mesh it
    outline = rhino3dm.Circle(rhino3dm.Point3d(0, 0, 0), 50.0).ToNurbsCurve()
    model.Objects.AddBrep(rhino3dm.Brep.CreateTrimmedPlane(rhino3dm.Plane.WorldXY(), outline))
    model.Write(str(BAD / "trimmed.3dm"), 7)


if __name__ == "__main__":
    main()
