"""The bending method's figures (fourdmesh.flatten.chebyshev.stats): typed per stage, true to the
FlatMesh they describe, and written into report.json exactly as the string-keyed dicts were."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fourdmesh.design import DesignOptions, run_design
from fourdmesh.flatten import chebyshev as ch
from fourdmesh.mesh import samples
from fourdmesh.profile import load_profile
from fourdmesh.report import jsonable


@pytest.fixture(scope="module")
def saddle():
    s = samples.saddle(200.0, 30.0, n=40)
    return s, ch.flatten_bending(s, spacing_mm=12.0)


def test_flatten_bending_reports_its_figures(saddle):
    s, f = saddle
    st = f.info
    assert isinstance(st, ch.BendingStats)
    assert st.max_principal_curvature_per_mm == pytest.approx(2 * 30.0 / 100.0**2, rel=0.02)
    assert st.notes == ()  # a gentle saddle on a fine mesh: nothing to warn about
    # Each figure is what the FlatMesh itself shows.
    assert st.flat.nodes == len(f.vertices) and st.flat.unplaced_edges == 0
    theta = f.bend_angle_rad
    assert (st.arcs.convex_edges, st.arcs.concave_edges, st.arcs.straight_edges) == (
        int((theta >= ch.STRAIGHT_RAD).sum()), int((theta <= -ch.STRAIGHT_RAD).sum()),
        int((np.abs(theta) < ch.STRAIGHT_RAD).sum()))
    assert st.arcs.max_bend_angle_rad == np.abs(theta).max()
    assert st.arcs.max_arc_curvature_per_mm == pytest.approx((np.abs(theta) / f.target_length_mm).max())
    assert st.flat.flat_length_max_rel_error == pytest.approx(
        (np.abs(f.flat_length_mm - f.target_length_mm) / f.target_length_mm).max(), abs=1e-15)
    size = np.linalg.norm(np.ptp(s.vertices, axis=0))
    on_outline = ch.outline_distance(ch.extend_surface(s, 1.0), f.vertices_3d)[0] < 1e-6 * size
    assert st.flat.outline_nodes == int(on_outline.sum()) >= int((f.valence == 1).sum())
    # Grown nodes inside the outline hold every kept grid node (the rest: one moved end per trimmed edge).
    assert st.net.nodes >= st.trim.inside_nodes >= st.flat.nodes - st.trim.trimmed_edges
    assert st.trim.kept_edges + st.trim.trimmed_edges == len(f.edges) + st.flat.unplaced_edges
    assert st.net.grid_shape[0] * st.net.grid_shape[1] >= st.net.nodes
    assert st.extend.extension_mm == pytest.approx(3 * st.spacing_mm) and st.extend.band_faces > 0
    assert all(t >= 0 for t in vars(st.timings).values())
    assert st.arc_midpoints_3d.shape == (len(f.edges), 3)
    with pytest.raises(AttributeError):
        st.spacing_mm = 1.0  # frozen: a stage's figures are read, not edited downstream


def test_the_curvature_verdict_takes_the_larger_of_surface_and_arcs_and_skips_a_failed_fit(saddle):
    from dataclasses import replace

    st = saddle[1].info
    arc = st.arcs.max_arc_curvature_per_mm
    assert st.max_curvature_per_mm == max(arc, st.max_principal_curvature_per_mm)
    assert replace(st, max_principal_curvature_per_mm=float("nan")).max_curvature_per_mm == arc
    assert replace(st, max_principal_curvature_per_mm=2 * arc).max_curvature_per_mm == 2 * arc


def _same_json(got, want, path="") -> list[str]:
    """Where two JSON trees differ: keys and their order, types, values (floats to 1e-9; times only by key)."""
    if isinstance(want, dict):
        if not isinstance(got, dict) or list(got) != list(want):
            return [f"{path}: keys {list(got) if isinstance(got, dict) else got!r} != {list(want)}"]
        return [d for k in want for d in ([] if want[k] is None and k.endswith("_s") else
                                          _same_json(got[k], want[k], f"{path}/{k}"))]
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [f"{path}: {got!r} != {want!r}"]
        return [d for i, (g, w) in enumerate(zip(got, want)) for d in _same_json(g, w, f"{path}[{i}]")]
    if type(got) is not type(want) or (got != pytest.approx(want, rel=1e-9, abs=1e-15) if isinstance(want, float)
                                       else got != want):
        return [f"{path}: {got!r} != {want!r}"]
    return []


@pytest.mark.parametrize("case", ["saddle", "tight_cap"])
def test_report_bending_sections_are_what_the_string_keyed_stats_wrote(case):
    # The typed stats must not change report.json: the stage_info.chebyshev and geometry sections
    # of two bending designs (one within the curvature limit, one beyond it, with a note), key
    # for key and in order, against the file the dict-based stages wrote before the change.
    want = json.loads((Path(__file__).parent / "data" / "bending_report_sections.json").read_text())[case]
    surface, spacing = {"saddle": (samples.saddle(size_mm=100.0, height_mm=12.0, n=40), 25.0),
                        "tight_cap": (samples.spherical_cap(35.0, 0.8, n=20), 12.0)}[case]
    res = run_design(surface, DesignOptions(method="bending", net_spacing_mm=spacing, simulate=False),
                     load_profile("stacker_s4"))
    rep = jsonable(res.report())
    assert isinstance(res.flat.info, ch.BendingStats)
    got = {"chebyshev": rep["stage_info"]["chebyshev"], "geometry": rep["geometry"]}
    assert _same_json(got, want) == []
    assert json.loads(json.dumps(got)) == got  # plain JSON: the report writes it as it is
