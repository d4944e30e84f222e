"""preview.svg and the report on hand-built patterns (no flattening needed)."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from types import SimpleNamespace

import numpy as np
import pytest

from fourdmesh.pattern import actuate, preview
from fourdmesh import report
from fourdmesh.pattern.model import Layer, Toolpaths, ToolPath, BlockKind, FlatMesh
from fourdmesh.profile import load_profile

SVG = "{http://www.w3.org/2000/svg}"


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def grid_flat(n=3, size=60.0, shrink=(0.97, 0.9)):
    """An n x n grid of squares; the first edge shrinks a lot (infeasible), others a little."""
    ij = np.array([(i, j) for j in range(n + 1) for i in range(n + 1)], dtype=float)
    verts = ij * size
    idx = lambda i, j: j * (n + 1) + i  # noqa: E731
    edges = [(idx(i, j), idx(i + 1, j)) for j in range(n + 1) for i in range(n)]
    edges += [(idx(i, j), idx(i, j + 1)) for j in range(n) for i in range(n + 1)]
    edges = np.array(edges)
    target = np.full(len(edges), size * shrink[0])
    target[0] = size * shrink[1] * 0.8
    return FlatMesh("shrinkage", verts, edges, target, np.zeros(len(edges)))


def test_preview_draws_every_edge_coloured_by_distortion_and_flags_infeasible(profile):
    flat = grid_flat()
    pat = actuate.actuate_shrinkage(flat, alpha=0.78, layer_height_mm=0.1, beam_width_mm=7.3,
                                    beam_height_mm=4.0, profile=profile)
    assert list(pat.infeasible_edges) == [0]
    root = ET.fromstring(preview.svg_text(pat))
    groups = {g.get("id"): g for g in root.iter(f"{SVG}g")}
    lines = groups["distortion"].findall(f"{SVG}polyline")
    assert len(lines) == len(flat.edges)
    ratios = flat.flat_length_mm / flat.target_length_mm
    darkest = lines[int(np.argmax(ratios))].get("stroke")
    lightest = lines[int(np.argmin(ratios))].get("stroke")
    assert darkest != lightest
    assert sum(int(c, 16) for c in (darkest[1:3], darkest[3:5], darkest[5:7])) < \
        sum(int(c, 16) for c in (lightest[1:3], lightest[3:5], lightest[5:7]))
    polys = groups["blocks"].findall(f"{SVG}polygon")
    assert len(polys) == len(pat.blocks)
    assert len(groups["infeasible"].findall(f"{SVG}polyline")) == 2  # one per panel
    assert "infeasible edge (1)" in ET.tostring(groups["legend-kinds"], encoding="unicode")
    # y points up: the grid's top row is drawn above its bottom row.
    pts = [tuple(map(float, p.split(","))) for p in lines[-1].get("points").split()]
    bottom = [tuple(map(float, p.split(","))) for p in lines[0].get("points").split()]
    assert min(y for _, y in pts) < min(y for _, y in bottom)


def test_scale_bar_is_a_round_length_drawn_to_scale(profile):
    flat = grid_flat(size=100.0)
    pat = actuate.actuate_shrinkage(flat, alpha=0.78, layer_height_mm=0.1, beam_width_mm=7.3,
                                    beam_height_mm=4.0, profile=profile)
    root = ET.fromstring(preview.svg_text(pat))
    bar = next(g for g in root.iter(f"{SVG}g") if g.get("id") == "scale-bar")
    line = bar.find(f"{SVG}line")
    px = float(line.get("x2")) - float(line.get("x1"))
    label = bar.find(f"{SVG}text").text
    value, unit = label.split()
    mm = float(value) * (10 if unit == "cm" else 1)
    assert mm in (50.0, 100.0, 20.0)
    span_mm = 300.0 + 2 * 7.3
    assert px == pytest.approx(mm * preview.PANEL_PX / span_mm, abs=0.02)  # SVG keeps 2 decimals
    assert preview.nice_length_mm(73.0) == 50.0 and preview.nice_length_mm(0.3) == 0.2


def test_bending_preview_colours_actuators_by_constraint_side(profile):
    flat = grid_flat()
    flat.method = "bending"
    flat.target_length_mm = flat.flat_length_mm.copy()
    flat.bend_angle_rad = np.where(np.arange(len(flat.edges)) % 2 == 0, 0.3, -0.3)
    flat.bend_angle_rad[1] = 0.0
    pat = actuate.actuate_bending(flat, curve=[(4, 0.01), (10, 0.022)], layer_height_mm=0.2, beam_width_mm=7.3,
                                  beam_height_mm=4.0, profile=profile)
    text = preview.svg_text(pat)
    assert preview.CONVEX_COLOUR in text and preview.CONCAVE_COLOUR in text
    assert preview.KIND_COLOUR[BlockKind.POROUS] in text
    assert "bend angle" in text


def fake_result(pat, profile):
    """A finished design's plain data, with a one-move toolpath and a given estimate."""
    tp = Toolpaths([Layer(0, 0.1, 0.1, [ToolPath(np.array([[10.0, 20.0], [130.0, 95.0]]), BlockKind.PASSIVE, 0.9)])])
    est = SimpleNamespace(time_s=3725.4, filament_mm=12345.0, moves=10, layers=pat.n_layers, checkpoints=[])
    cal = SimpleNamespace(source="test calibration", calibrated=False, alpha_sigma=0.0)
    return SimpleNamespace(pattern=pat, profile=profile, estimate=est, toolpaths=tp, title="grid", gcode=["G28"] * 7,
                           surface_source="grid()", calibration=cal, timings={"flatten": 0.25},
                           stage_info={"decimate": {"faces_after": 9, "arr": np.arange(3)}}, notes=["a note"])


def test_report_counts_sizes_and_recipe(profile):
    flat = grid_flat()
    pat = actuate.actuate_shrinkage(flat, alpha=0.78, layer_height_mm=0.1, beam_width_mm=7.3,
                                    beam_height_mm=4.0, profile=profile)
    rep = report.build_report(fake_result(pat, profile))
    assert rep["counts"]["vertices"] == 16 and rep["counts"]["edges"] == 24
    assert rep["counts"]["joints"] == int((flat.valence > 2).sum()) == 12
    assert rep["counts"]["blocks"]["joint"] == 12
    assert rep["size_mm"] == {"x": 120.9, "y": 75.9, "z": 4.0}  # bead edges: + a line width
    assert rep["estimate"]["time"] == "1h 02min 05s"
    grams = 12345.0 * math.pi * (1.75 / 2) ** 2 * 1.24 / 1000
    assert rep["estimate"]["filament_g"] == pytest.approx(grams, abs=0.05)
    assert rep["feasibility"]["infeasible_count"] == 1
    row = rep["feasibility"]["infeasible_edges"][0]
    assert row["edge"] == 0 and row["required"] == pytest.approx(pat.required_mm[0])
    assert rep["trigger"]["water_temp_f"] == pytest.approx(79.4 * 9 / 5 + 32, abs=0.05)
    text = report.format_report(rep)
    assert "alpha = 0.780" in text
    assert "not calibrated" in text and "test calibration" in text
    assert "edge 0 (0-1): needs" in text
    assert "re-solidifies" in text and "a note" in text
    assert rep["stage_info"]["decimate"]["arr"] == [0, 1, 2]
    import json

    json.dumps(rep)  # plain data throughout
