"""The density search judges each try by the per-edge figures only (no blocks cut), then cuts the
chosen try's blocks: the same tries, verdict and pattern as cutting every try's blocks.

Inputs are surfaces the search was not tuned on, of several curvatures and sizes: caps curved
enough that the first length is infeasible (two and three tries), a dome, a saddle and the wavy
lampshade panel.
"""

from __future__ import annotations

import numpy as np
import pytest

from fourdmesh import design
from fourdmesh.design import DesignOptions, run_design
from fourdmesh.flatten.layout import budget_layout
from fourdmesh.flatten.shrinkage import flatten_shrinkage
from fourdmesh.mesh import samples
from fourdmesh.mesh.decimation import decimate
from fourdmesh.pattern.actuate import actuate_shrinkage
from fourdmesh.pattern.density import _worst_and_needed
from fourdmesh.profile import load_profile

PROFILE = load_profile("stacker_s4")

SURFACES = {
    "cap r80 1.05 rad": lambda: samples.spherical_cap(80.0, 1.05, 14),  # 25 mm infeasible, 27.5 not
    "cap r90 1.05 rad": lambda: samples.spherical_cap(90.0, 1.05, 16),  # three tries
    "dome 110x35": lambda: samples.dome(110.0, 35.0, 16),
    "saddle 150x30": lambda: samples.saddle(150.0, 30.0, 16),
    "lampshade": lambda: samples.lampshade(n=24),
}


def _edge_figures(pattern):
    return (pattern.required_mm, pattern.available_mm, pattern.feasible, pattern.actuator_length_mm)


@pytest.mark.parametrize("name, length", [("cap r80 1.05 rad", 25.0), ("saddle 150x30", 31.0), ("lampshade", 27.0)])
def test_figures_without_blocks_are_those_with_them(name, length):
    mesh, _ = decimate(SURFACES[name](), edge_length_mm=length)
    flat, _ = budget_layout(flatten_shrinkage(mesh), mesh.faces, 0.7, 7.3, PROFILE)
    kw = dict(alpha=0.7, layer_height_mm=0.2, beam_width_mm=7.3, beam_height_mm=1.0, profile=PROFILE)
    light, full = actuate_shrinkage(flat, blocks=False, **kw), actuate_shrinkage(flat, **kw)
    assert light.blocks == [] and len(full.blocks) > len(flat.edges)
    for a, b in zip(_edge_figures(light), _edge_figures(full)):
        np.testing.assert_array_equal(a, b)
    assert light.params == full.params and light.notes == full.notes
    assert _worst_and_needed(light) == _worst_and_needed(full)


def _blocks(pattern):
    return [(b.kind, b.layers, b.raster_angle_rad, b.density, np.asarray(b.outline).tobytes()) for b in pattern.blocks]


@pytest.mark.parametrize("name", list(SURFACES))
def test_search_with_light_tries_is_the_search_with_blocks(name, monkeypatch):
    options = DesignOptions(allow_infeasible=True, simulate=False)
    monkeypatch.setenv("FOURDMESH_NO_FORK", "1")
    light = run_design(SURFACES[name](), options, PROFILE)
    full_actuate = design.actuate_with_calibration
    calls = []

    def with_blocks(flat, cal, options, profile, *, blocks=True):
        calls.append(blocks)
        return full_actuate(flat, cal, options, profile)  # every try cut into blocks, as before

    monkeypatch.setattr(design, "actuate_with_calibration", with_blocks)
    full = run_design(SURFACES[name](), options, PROFILE)
    assert calls.count(False) == len(full.verdict.tries)  # the search asked for figures only
    assert light.verdict == full.verdict
    assert _blocks(light.pattern) == _blocks(full.pattern)
    assert light.pattern.notes == full.pattern.notes
    assert light.gcode == full.gcode
    if name.startswith("cap"):  # the inputs where the search has more than one try to judge
        assert len(light.verdict.tries) > 1
