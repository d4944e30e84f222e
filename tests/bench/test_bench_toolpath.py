"""Benchmarks of the toolpath / G-code / estimate stages (``pytest -m bench -s tests/bench/test_bench_toolpath.py``).

Figures are ratios against references measured in the same run, so they mean the same on a
loaded machine:

* planning ~2,000 blocks x 20 layers, against clipping every raster line of every block on
  every layer with shapely (the straightforward way, no reuse);
* writing / estimating the G-code, against ``gcodeparse.scan_safety`` over the same lines.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import shapely

from fourdmesh.pattern import actuate
from fourdmesh.fabrication import gcode, placement
from fourdmesh.fabrication.estimate import estimate_lines
from fourdmesh.fabrication.safety import limits_from_profile, scan_safety
from fourdmesh.pattern.model import FlatMesh
from fourdmesh.profile import load_profile
from fourdmesh.fabrication.toolpath import plan_toolpaths

pytestmark = pytest.mark.bench


def grid_pattern(profile, nx=20, ny=14, step_mm=20.0, seed=1):
    """A jittered triangulated grid through actuate_shrinkage: beams, actuators, joints."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(nx) * step_mm, np.arange(ny) * step_mm)
    verts = np.c_[xs.ravel(), ys.ravel()] + rng.normal(0, step_mm / 15, (nx * ny, 2))
    edges = []
    for j in range(ny):
        for i in range(nx):
            v = j * nx + i
            edges += [(v, v + 1)] if i + 1 < nx else []
            edges += [(v, v + nx)] if j + 1 < ny else []
            edges += [(v, v + nx + 1)] if i + 1 < nx and j + 1 < ny else []
    edges = np.array(edges)
    l0 = np.linalg.norm(verts[edges[:, 1]] - verts[edges[:, 0]], axis=1)
    flat = FlatMesh("shrinkage", verts, edges, l0 * rng.uniform(0.93, 1.0, len(edges)), np.zeros(len(edges)))
    return actuate.actuate_shrinkage(flat, alpha=0.78, layer_height_mm=0.2, beam_width_mm=7.3,
                                     beam_height_mm=4.0, profile=profile)


def naive_clip_s(pattern, width_mm):
    """Every block, every layer: inset with shapely, clip each raster line with shapely."""
    t0 = time.perf_counter()
    for block in pattern.blocks:
        poly = shapely.Polygon(block.outline)
        c, s = math.cos(block.raster_angle_rad), math.sin(block.raster_angle_rad)
        for _ in range(*block.layers):
            region = poly.buffer(-width_mm / 2)
            if region.is_empty:
                continue
            centre = np.array(region.centroid.coords[0])
            reach = math.dist(*np.array(region.bounds).reshape(2, 2)) / 2 + 1
            offsets = np.arange(-reach, reach, width_mm / block.density)
            normal, along = np.array([-s, c]), np.array([c, s])
            lines = shapely.linestrings([[centre + o * normal - reach * along, centre + o * normal + reach * along]
                                         for o in offsets])
            shapely.intersection(lines, region)
    return time.perf_counter() - t0


def test_bench_plan_2000_blocks():
    profile = load_profile("stacker_s4")
    pattern = grid_pattern(profile)
    t0 = time.perf_counter()
    tp = plan_toolpaths(pattern, profile)
    ours = time.perf_counter() - t0
    ref = naive_clip_s(pattern, profile.process.line_width_mm)
    paths = sum(len(layer.paths) for layer in tp.layers)
    print(f"\nplan_toolpaths: {len(pattern.blocks)} blocks x {pattern.n_layers} layers, {paths} paths: "
          f"{ours:.2f} s; naive per-layer shapely clip (no overlap, no order) {ref:.2f} s; ratio {ours / ref:.2f}")
    assert len(tp.layers) == 20


def test_bench_gcode_and_estimate():
    profile = load_profile("stacker_s4")
    tp = placement.place_on_bed(plan_toolpaths(grid_pattern(profile, nx=12, ny=10), profile), profile)
    t0 = time.perf_counter()
    program = gcode.build_gcode(tp, profile, title="bench")
    build = time.perf_counter() - t0
    lines = program.lines
    t0 = time.perf_counter()
    est = estimate_lines(lines, profile)
    estimate = time.perf_counter() - t0
    t0 = time.perf_counter()
    list(scan_safety(lines, limits_from_profile(profile)))
    scan = time.perf_counter() - t0
    print(f"\nbuild_gcode: {len(lines)} lines in {build:.2f} s ({build / scan:.2f} x scan_safety); "
          f"estimate_lines alone {estimate:.2f} s ({estimate / scan:.2f} x scan_safety, "
          f"{len(lines) / estimate:,.0f} lines/s); scan_safety {scan:.2f} s; "
          f"print time {est.time_s / 3600:.2f} h")
    assert est.time_s == pytest.approx(program.estimate.time_s)
