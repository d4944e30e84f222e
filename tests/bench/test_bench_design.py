"""Whole `design` on a 100,000-face input: goal <= 3 s wall on the 2-core machine.

    python3 -m pytest -m bench -s tests/bench/test_bench_design.py

Prints the wall time, the stage split, and the ratio against a reference measured in the
same run (sorting 2 million floats with numpy: a fixed amount of single-core work, so the
ratio is comparable across machines and loads).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from fourdmesh import samples
from fourdmesh.design import DesignOptions, run_design, write_outputs
from fourdmesh.profile import load_profile

GOAL_S = 3.0


def reference_s() -> float:
    data = np.random.default_rng(0).random(2_000_000)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        np.sort(data)
        best = min(best, time.perf_counter() - t0)
    return best


def leaf_100k_stl(folder):
    """The demo leaf (300 x 150 mm) triangulated like a fine CAD export (~100k faces), as an STL."""
    import trimesh

    surface = samples.leaf_lampshade(spacing_mm=0.68)
    path = folder / "leaf_100k.stl"
    trimesh.Trimesh(surface.vertices, surface.faces, process=False).export(path)
    return surface, path


@pytest.mark.bench
def test_bench_design_100k_faces(tmp_path, monkeypatch):
    monkeypatch.setenv("FOURDMESH_DATA_DIR", str(tmp_path / "data"))
    surface, path = leaf_100k_stl(tmp_path)
    assert 80_000 <= len(surface.faces) <= 130_000, len(surface.faces)
    profile = load_profile("stacker_s4")
    ref = reference_s()
    t0 = time.perf_counter()
    result = run_design(path, DesignOptions(method="shrinkage", allow_infeasible=True), profile)
    t_design = time.perf_counter() - t0
    t1 = time.perf_counter()
    write_outputs(result, tmp_path / "out")
    t_write = time.perf_counter() - t1
    wall = t_design + t_write
    split = ", ".join(f"{k} {v:.3f}" for k, v in result.timings.items())
    print(f"\ndesign of {len(surface.faces)} faces -> {len(result.flat.edges)} beams, "
          f"{len(result.pattern.blocks)} blocks, {result.pattern.n_layers} layers, {len(result.gcode)} G-code lines")
    print(f"wall {wall:.3f} s (run_design {t_design:.3f} s + write_outputs {t_write:.3f} s); goal {GOAL_S:g} s")
    print(f"stages (s): {split}")
    print(f"reference (numpy sort of 2M floats) {ref * 1000:.1f} ms; wall / reference = {wall / ref:.0f}")
    assert result.gcode and result.estimate.time_s > 0
