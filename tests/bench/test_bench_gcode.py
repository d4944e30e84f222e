"""The G-code + estimate stage (place_on_bed, build_gcode) on a large real pattern.

    python3 -m pytest -m bench -s -q tests/bench/test_bench_gcode.py

The machine is shared and noisy, so the figure that counts is a ratio against a reference
measured in the same run on the same program: ``gcodeparse.scan_safety`` over its lines
(one plain pass over the text, about what reading the program back once costs). Before the
fast stage, build_gcode estimated and scanned its own text again (estimate_lines +
scan_safety); that old way is timed here too, as ``re-read``.
"""

from __future__ import annotations

import time

import pytest
from test_bench_toolpath import grid_pattern

from fourdmesh.fabrication import gcode, placement
from fourdmesh.fabrication.estimate import estimate_lines
from fourdmesh.fabrication.safety import limits_from_profile, scan_safety
from fourdmesh.profile import load_profile
from fourdmesh.fabrication.toolpath import plan_toolpaths

pytestmark = pytest.mark.bench


def best_of(n, fn):
    best, out = float("inf"), None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def test_bench_place_and_build_gcode():
    profile = load_profile("stacker_s4")
    local = plan_toolpaths(grid_pattern(profile, nx=20, ny=14), profile)
    t_place, placed = best_of(3, lambda: placement.place_on_bed(local, profile))
    t_build, program = best_of(3, lambda: gcode.build_gcode(placed, profile, title="bench"))
    lines = program.lines
    t_scan, _ = best_of(3, lambda: list(scan_safety(lines, limits_from_profile(profile))))
    t_text, text = best_of(1, lambda: estimate_lines(lines, profile))
    stage = t_place + t_build
    print(f"\n{len(lines)} G-code lines, {len(placed.layers)} layers; print time {program.estimate.time_s / 3600:.2f} h")
    print(f"place_on_bed {t_place:.3f} s + build_gcode {t_build:.3f} s = {stage:.3f} s "
          f"({stage / len(lines) * 1e6:.2f} us/line)")
    print(f"reference scan_safety over the lines {t_scan:.3f} s; stage / scan_safety = {stage / t_scan:.2f}")
    print(f"re-read (estimate_lines {t_text:.3f} s + scan_safety): {(t_text + t_scan) / t_scan:.2f} x scan_safety")
    assert program.estimate.time_s == text.time_s
