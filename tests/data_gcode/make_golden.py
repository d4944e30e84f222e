"""Regenerate the G-code golden files (run from the repository root; see README.md here).

    python3 tests/data_gcode/make_golden.py

Each case stores its input -- the toolpaths of a real pattern in the pattern frame, before
placement -- and the program ``place_on_bed`` + ``build_gcode`` made of them, so that the
golden test depends on gcode.py alone (not on how actuate/toolpath build the pattern).
"""

from __future__ import annotations

import gzip
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "bench"))

from fourdmesh.fabrication import gcode, placement  # noqa: E402
from fourdmesh.pattern.model import BlockKind, Layer, ToolPath, Toolpaths  # noqa: E402
from fourdmesh.profile import load_profile  # noqa: E402
from fourdmesh.fabrication.toolpath import plan_toolpaths  # noqa: E402

# (name, profile, process changes, grid nx, ny)
CASES = [
    ("grid_stacker", "stacker_s4", {}, 4, 3),
    ("grid_marlin_hop", "generic_marlin", {"z_hop_mm": 0.3, "line_width_mm": 0.9}, 3, 3),
]
META = {"method": "shrinkage", "edges": 7}


def case_profile(name: str, changes: dict):
    profile = load_profile(name)
    return profile.model_copy(update={"process": profile.process.model_copy(update=changes)}) if changes else profile


def save_toolpaths(path: Path, tp: Toolpaths) -> None:
    """Distinct paths once (layers share them) and each layer's list of path numbers."""
    ids: dict[int, int] = {}
    paths: list[ToolPath] = []
    for layer in tp.layers:
        for p in layer.paths:
            if id(p) not in ids:
                ids[id(p)] = len(paths)
                paths.append(p)
    sizes = np.array([len(p.points) for p in paths])
    np.savez_compressed(
        path, points=np.vstack([p.points for p in paths]), sizes=sizes,
        kinds=np.array([p.kind.value for p in paths]), widths=np.array([p.width_mm for p in paths]),
        extrude=np.array([p.extrude for p in paths]),
        layer_meta=np.array([(l.index, l.z_mm, l.height_mm) for l in tp.layers]),
        layer_sizes=np.array([len(l.paths) for l in tp.layers]),
        layer_paths=np.array([ids[id(p)] for l in tp.layers for p in l.paths], dtype=np.int64),
    )


def load_toolpaths(path: Path) -> Toolpaths:
    d = np.load(path)
    cuts = np.cumsum(d["sizes"])[:-1]
    paths = [ToolPath(pts, BlockKind(k), float(w), bool(e))
             for pts, k, w, e in zip(np.split(d["points"], cuts), d["kinds"], d["widths"], d["extrude"])]
    refs = np.split(d["layer_paths"], np.cumsum(d["layer_sizes"])[:-1])
    return Toolpaths([Layer(int(i), float(z), float(h), [paths[j] for j in r])
                      for (i, z, h), r in zip(d["layer_meta"], refs)])


def main() -> None:
    from test_bench_toolpath import grid_pattern

    for name, prof_name, changes, nx, ny in CASES:
        profile = case_profile(prof_name, changes)
        local = plan_toolpaths(grid_pattern(profile, nx=nx, ny=ny), profile)
        save_toolpaths(HERE / f"{name}.npz", local)
        local = load_toolpaths(HERE / f"{name}.npz")
        lines = gcode.build_gcode(placement.place_on_bed(local, profile), profile, title=name, meta=META).lines
        with gzip.open(HERE / f"{name}.gcode.gz", "wt", encoding="utf-8") as fh:
            fh.write("\n".join(lines) + "\n")
        print(name, len(lines), "lines")


if __name__ == "__main__":
    main()
