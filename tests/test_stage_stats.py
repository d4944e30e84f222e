"""The flattening stages' figures (flatten.chebyshev.stats for bending, flatten.shrinkage.ShrinkageStats):
typed, true to the FlatMesh they describe, and written into report.json exactly as the string-keyed
dicts were (tests/data/stage_report_sections.json holds what those wrote)."""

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


BEFORE = Path(__file__).parent / "data" / "stage_report_sections.json"


def _same_json(got, want, path="", *, values=True) -> list[str]:
    """Where two JSON trees differ: keys and their order, types, and (``values``) values -- floats to
    1e-9, times only by key."""
    if isinstance(want, dict):
        if not isinstance(got, dict) or list(got) != list(want):
            return [f"{path}: keys {list(got) if isinstance(got, dict) else got!r} != {list(want)}"]
        return [d for k in want for d in ([] if want[k] is None and k.endswith("_s") else
                                          _same_json(got[k], want[k], f"{path}/{k}", values=values))]
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [f"{path}: {got!r} != {want!r}"]
        return [d for i, (g, w) in enumerate(zip(got, want)) for d in _same_json(g, w, f"{path}[{i}]", values=values)]
    if type(got) is not type(want) or values and (
            got != pytest.approx(want, rel=1e-9, abs=1e-15) if isinstance(want, float) else got != want):
        return [f"{path}: {got!r} != {want!r}"]
    return []


@pytest.mark.parametrize("case", ["saddle", "tight_cap"])
def test_report_bending_sections_are_what_the_string_keyed_stats_wrote(case):
    # The typed stats must not change report.json: the stage_info.chebyshev and geometry sections
    # of two bending designs (one within the curvature limit, one beyond it, with a note), key
    # for key and in order, against the file the dict-based stages wrote before the change.
    want = json.loads(BEFORE.read_text())[case]
    surface, spacing = {"saddle": (samples.saddle(size_mm=100.0, height_mm=12.0, n=40), 25.0),
                        "tight_cap": (samples.spherical_cap(35.0, 0.8, n=20), 12.0)}[case]
    res = run_design(surface, DesignOptions(method="bending", net_spacing_mm=spacing, simulate=False),
                     load_profile("stacker_s4"))
    rep = jsonable(res.report())
    assert isinstance(res.flat.info, ch.BendingStats)
    got = {"chebyshev": rep["stage_info"]["chebyshev"], "geometry": rep["geometry"]}
    assert _same_json(got, want) == []
    assert json.loads(json.dumps(got)) == got  # plain JSON: the report writes it as it is


@pytest.fixture(scope="module")
def shrinkage_cap():
    res = run_design(samples.spherical_cap(100.0, 0.6, n=20),
                     DesignOptions(method="shrinkage", edge_length_mm=30.0, simulate=False), load_profile("stacker_s4"))
    return res, jsonable(res.report())


def test_report_shrinkage_sections_keep_their_keys_and_say_what_the_flat_mesh_shows(shrinkage_cap):
    # Keys, order and types as the dict-based flattening wrote them (the values there were the same
    # to the last digit when the stats became typed); the values are checked against the FlatMesh
    # itself, so a change of the numerics (SPEED's) does not need this file rewritten.
    from fourdmesh.flatten.shrinkage import ShrinkageStats

    want = json.loads(BEFORE.read_text())["shrinkage_cap"]
    res, rep = shrinkage_cap
    got = {"flatten": rep["stage_info"]["flatten"], "geometry": rep["geometry"], "decimate": rep["stage_info"]["decimate"]}
    assert _same_json(got, want, values=False) == []
    flat, fl = res.flat, got["flatten"]
    assert isinstance(flat.info, ShrinkageStats)
    ratio = flat.flat_length_mm / flat.target_length_mm
    assert fl["edges"] == len(flat.edges) and fl["scale"] == flat.scale
    assert fl["max_length_ratio"] == pytest.approx(ratio.max(), rel=1e-12)
    assert fl["min_length_ratio"] == pytest.approx(ratio.min(), rel=1e-12) and ratio.min() >= 1.0
    assert fl["max_shrink_fraction"] == pytest.approx(1 - 1 / ratio.max(), rel=1e-12)
    tri = flat.vertices[flat.faces]
    u, v = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    assert fl["flipped_faces"] == int((area <= 0).sum()) == 0
    assert fl["conformal_max_length_ratio"] >= 1.0 and fl["solver_iterations"] >= 1
    assert got["geometry"]["max_length_ratio"] == fl["max_length_ratio"]
    assert got["geometry"]["conformal_max_length_ratio"] == fl["conformal_max_length_ratio"]


def test_report_decimate_section_says_what_the_decimated_mesh_is(shrinkage_cap):
    from fourdmesh.mesh.decimation import DecimationStats, decimate

    res, rep = shrinkage_cap
    dec, flat = rep["stage_info"]["decimate"], res.flat
    # The shrinkage FlatMesh is the decimated mesh laid flat: its 3D vertices, faces and edges.
    V, F, l1 = flat.vertices_3d, flat.faces, flat.target_length_mm
    assert (dec["faces_before"], dec["faces_after"], dec["vertices_after"], dec["edges"]) == (
        len(samples.spherical_cap(100.0, 0.6, n=20).faces), len(F), len(V), len(flat.edges))
    assert (dec["mean_edge_length_mm"], dec["min_edge_length_mm"], dec["max_edge_length_mm"]) == pytest.approx(
        (l1.mean(), l1.min(), l1.max()), rel=1e-12)
    tri = V[F]
    cos = [np.einsum("ij,ij->i", tri[:, (k + 1) % 3] - tri[:, k], tri[:, (k + 2) % 3] - tri[:, k])
           / np.linalg.norm(tri[:, (k + 1) % 3] - tri[:, k], axis=1) / np.linalg.norm(tri[:, (k + 2) % 3] - tri[:, k], axis=1)
           for k in range(3)]
    assert dec["min_angle_deg"] == pytest.approx(np.degrees(np.arccos(np.clip(cos, -1, 1))).min(), rel=1e-9)
    assert dec["edge_length_target_mm"] == 30.0 and dec["final_tries"] >= 1
    # Nothing to collapse: the same surface back, and no collapse fields in the report.
    coarse = samples.spherical_cap(100.0, 0.6, n=3)
    out, st = decimate(coarse, faces=10**6)
    assert out is coarse and isinstance(st, DecimationStats) and not st.collapsed
    assert list(st.as_report()) == ["faces_before", "target_faces", "edge_length_target_mm", "faces_after",
                                    "vertices_after", "edges", "mean_edge_length_mm", "min_edge_length_mm",
                                    "max_edge_length_mm", "min_angle_deg", "outline_deviation_mm"]
    assert st.faces_after == st.faces_before == len(coarse.faces) and st.outline_deviation_mm < 1e-9
