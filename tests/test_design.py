"""`design` end to end: generated and real surfaces -> G-code, pattern.json, preview, report.

The G-code is checked from its own text: every move inside the bed, one layer per layer of
the pattern, extrusion per mm equal to the bead's cross-section, and the shrinkage pattern's
predicted lengths after triggering equal to the surface's edge lengths.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from fourdmesh.mesh import samples
from fourdmesh.cli import main
from fourdmesh.design import DesignOptions, pattern_json, run_design, write_outputs
from fourdmesh.fabrication.tokens import COLUMNS, read_program
from fourdmesh.pattern.model import BlockKind
from fourdmesh.profile import load_profile
from fourdmesh.mesh.io import load_surface

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


_CACHE: dict = {}


def design(name, surface, profile, **opts):
    """One design per case for the whole module (the stages are the slow part); no prediction
    unless asked (test_design_simulate.py tests it)."""
    if name not in _CACHE:
        _CACHE[name] = run_design(surface, DesignOptions(**{"simulate": False, **opts}), profile)
    return _CACHE[name]


def real_patch(path, fraction=0.5):
    """The central part of a real scanned mesh: the faces within ``fraction`` of its radius.

    The whole patches curve more than any shrinkage can follow (their conformal maps stretch
    some edges by 1.3-1.45, beyond 1 / alpha); their middles are what the method can make.
    """
    import trimesh

    from fourdmesh.mesh.surface import Surface

    s = load_surface(path)
    centres = s.vertices[s.faces].mean(axis=1)
    d = np.linalg.norm(centres - s.vertices.mean(axis=0), axis=1)
    m = trimesh.Trimesh(s.vertices, s.faces[d <= fraction * d.max()], process=False)
    m.remove_unreferenced_vertices()
    piece = max(m.split(only_watertight=False), key=lambda p: len(p.faces))
    return Surface(piece.vertices, piece.faces, f"{Path(path).name} (central patch)")


# Small parts (about 100 mm) and 2 mm beams (20 layers at the 0.1 mm the shrinkage method
# picks) keep the G-code short, so the default run stays fast; the geometry is the same.
BEAM_H = 2.0
SHRINK_CASES = {
    "cap": (lambda: samples.spherical_cap(radius_mm=80.0, half_angle_rad=0.6, n=24),  # predicted: its files are checked
            {"edge_length_mm": 30.0, "beam_height_mm": BEAM_H, "simulate": True}),
    "dome": (lambda: samples.dome(radius_mm=50.0, height_mm=12.0, n=24),
             {"edge_length_mm": 30.0, "beam_height_mm": BEAM_H}),
    "saddle": (lambda: samples.saddle(size_mm=90.0, height_mm=8.0, n=24),
               {"edge_length_mm": 30.0, "beam_height_mm": BEAM_H}),
    "bunny": (lambda: real_patch(DATA / "bunny_patch.stl"), {"edge_length_mm": 40.0, "beam_height_mm": BEAM_H}),
    # A whole real scan patch as a user gives it (the length the default search ends at).
    "bunny_back": (lambda: load_surface(DATA / "bunny_back.stl"), {"edge_length_mm": 55.0, "beam_height_mm": BEAM_H}),
}


def gcode_moves(lines):
    """(x, y, z, e_delta, xy length, x0, y0) per G0/G1 move: XYZ where the nozzle is (G90/G91
    followed), E as written (relative, M83).

    Read with the tokeniser's arrays (half a million lines a design), a stretch of one mode at
    a time; a command that would change what the words mean otherwise is refused, not misread.
    """
    cols = [COLUMNS.index(axis) for axis in "XYZE"]
    rows, modes, n_moves = [], [], 0
    for chunk in read_program(lines):
        moving = (chunk.code == 0) | (chunk.code == 1)
        before = np.cumsum(moving) - moving  # moves before each line of the chunk
        rows.append(chunk.words[moving][:, cols])
        modes += [(n_moves + int(before[i]), cmd.code) for i, cmd in chunk.commands
                  if cmd.code in ("M82", "M83", "G90", "G91", "G20", "G2", "G3")
                  or (cmd.code == "G92" and set(cmd.params) - {"E"})]
        n_moves += int(moving.sum())
    codes = [c for _, c in modes]
    assert "M83" in codes and not set(codes) - {"M83", "G90", "G91"}, f"not absolute XYZ and relative E: {codes}"
    w = np.concatenate(rows)
    xyz, at = np.zeros((len(w) + 1, 3)), np.zeros(3)  # the machine starts at 0
    cuts = [(p, c) for p, c in modes if c in ("G90", "G91")] + [(len(w), None)]
    start, relative = 0, False
    for p, code in cuts:
        part = w[start:p, :3]
        if relative:
            part = at + np.cumsum(np.nan_to_num(part), axis=0)
        else:
            part = np.vstack([at, part])
            idx = np.where(np.isnan(part), 0, np.arange(len(part))[:, None])
            part = np.take_along_axis(part, np.maximum.accumulate(idx, axis=0), axis=0)[1:]
        xyz[1 + start:1 + p] = part
        at = xyz[p] if p > start else at
        start, relative = p, code == "G91"
    x0, y0 = xyz[:-1, 0], xyz[:-1, 1]
    x, y, z = xyz[1:].T
    return np.column_stack([x, y, z, np.nan_to_num(w[:, 3]), np.hypot(x - x0, y - y0), x0, y0])


@pytest.mark.parametrize("case", list(SHRINK_CASES))
def test_shrinkage_gcode_stays_on_the_bed_with_the_right_layers(case, profile):
    make, opts = SHRINK_CASES[case]
    res = design(case, make(), profile, **opts)
    moves = gcode_moves(res.gcode)
    xmin, ymin, xmax, ymax = profile.printable_xy_mm
    printing = (moves[:, 3] > 0) & (moves[:, 4] > 0)
    p = moves[printing]
    assert len(p) > 100
    assert p[:, 0].min() >= xmin - 1e-6 and p[:, 0].max() <= xmax + 1e-6
    assert p[:, 1].min() >= ymin - 1e-6 and p[:, 1].max() <= ymax + 1e-6
    assert moves[:, 0].min() >= 0 and moves[:, 0].max() <= profile.build_volume.x_mm
    assert moves[:, 1].min() >= 0 and moves[:, 1].max() <= profile.build_volume.y_mm
    # One printing height per layer, the top one at the beam height.
    heights = np.unique(np.round(p[:, 2], 4))
    pat = res.pattern
    assert len(heights) == pat.n_layers == round(BEAM_H / pat.layer_height_mm)
    assert heights.max() == pytest.approx(pat.n_layers * pat.layer_height_mm, abs=1e-3)
    assert sum(1 for line in res.gcode if line.startswith(";LAYER:")) == pat.n_layers


@pytest.mark.parametrize("case", ["cap", "saddle"])
def test_extrusion_per_mm_matches_the_bead_cross_section(case, profile):
    make, opts = SHRINK_CASES[case]
    res = design(case, make(), profile, **opts)
    moves = gcode_moves(res.gcode)
    h = res.pattern.layer_height_mm
    upper = (moves[:, 2] > 1.5 * h) & (moves[:, 3] > 0) & (moves[:, 4] > 1.0)
    e_per_mm = moves[upper, 3] / moves[upper, 4]
    pr = profile.process
    w = pr.line_width_mm
    # The bead is a rectangle with semicircular sides (Slic3r's flow model), w wide and h high.
    bead_mm2 = ((w - h) * h + math.pi * (h / 2) ** 2) * pr.extrusion_multiplier
    expected = bead_mm2 / (math.pi * (profile.filament_diameter_mm / 2) ** 2)
    median = float(np.median(e_per_mm))
    assert median == pytest.approx(expected, rel=0.01)
    # Every line of a layer is the same bead: the spread is round-off, not a different section.
    assert np.percentile(e_per_mm, 95) / np.percentile(e_per_mm, 5) < 1.02


@pytest.mark.parametrize("case", list(SHRINK_CASES))
def test_predicted_lengths_after_shrink_equal_the_surface(case, profile):
    make, opts = SHRINK_CASES[case]
    res = design(case, make(), profile, **opts)
    pat, flat = res.pattern, res.flat
    alpha = pat.params["alpha"]
    # The 3D lengths come from where each flat vertex goes on the surface, not from target_length.
    v3 = flat.vertices_3d
    l3d = np.linalg.norm(v3[flat.edges[:, 1]] - v3[flat.edges[:, 0]], axis=1)
    ok = pat.feasible
    assert ok.mean() > 0.5, f"{case}: only {ok.sum()} of {len(ok)} edges feasible"
    # What is printed: the mean length of the actuator block's lengthwise lines (its area over
    # the beam width; a mitred end runs on into the joint, so its extent along the beam is more).
    from shapely.geometry import Polygon

    printed = np.zeros(len(flat.edges))
    for b in pat.blocks:
        if b.kind is BlockKind.ACTUATOR:
            printed[b.edge] = Polygon(b.outline).area / pat.beam_width_mm
    predicted = flat.flat_length_mm - (1 - alpha) * printed
    rel = np.abs(predicted[ok] - l3d[ok]) / l3d[ok]
    assert rel.max() < 0.005
    # Infeasible edges print their best effort and fall short by what the report says.
    bad = ~ok
    if bad.any():
        short = flat.flat_length_mm[bad] - (1 - alpha) * printed[bad] - l3d[bad]
        np.testing.assert_allclose(short, pat.required_mm[bad] - pat.available_mm[bad], rtol=1e-6, atol=1e-6)


def test_write_outputs_writes_a_consistent_set(profile, tmp_path):
    make, opts = SHRINK_CASES["cap"]
    res = design("cap", make(), profile, **opts)
    out = tmp_path / "out"
    written = write_outputs(res, out, gcode=True)
    assert sorted(p.name for p in out.iterdir()) == sorted(written) == sorted(
        ["pattern.gcode", "pattern.json", "preview.svg", "report.txt", "report.json", "simulation.json",
         "predicted.obj"])
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging folder left behind
    pj = json.loads((out / "pattern.json").read_text())
    assert len(pj["vertices"]) == len(res.flat.vertices)
    assert len(pj["edges"]) == len(res.flat.edges)
    e0 = pj["edges"][0]
    assert set(e0) >= {"vertices", "l0_mm", "l1_mm", "actuator_length_mm", "required", "available", "feasible",
                       "blocks"}
    kinds = {b["kind"] for e in pj["edges"] for b in e["blocks"]}
    assert kinds == {"passive", "actuator"}
    valence = res.flat.valence
    for vb in pj["vertex_blocks"]:
        assert vb["kind"] == ("joint" if valence[vb["vertex"]] > 2 else "passive")
    n_blocks = sum(len(e["blocks"]) for e in pj["edges"]) + len(pj["vertex_blocks"])
    assert n_blocks == len(res.pattern.blocks)
    # Pattern frame + bed offset = where the G-code prints: every vertex of the flat mesh
    # lies inside the printed extent on the bed.
    off = np.array(pj["bed_offset_mm"])
    x0, y0, x1, y1 = res.stage_info["placement"]["bed_extent_mm"]
    on_bed = np.array(pj["vertices"]) + off
    assert (on_bed[:, 0] >= x0).all() and (on_bed[:, 0] <= x1).all()
    assert (on_bed[:, 1] >= y0).all() and (on_bed[:, 1] <= y1).all()
    svg = ET.fromstring((out / "preview.svg").read_text())
    ids = {el.get("id") for el in svg.iter() if el.get("id")}
    assert {"distortion", "blocks", "legend-values", "legend-kinds", "scale-bar"} <= ids
    text = (out / "report.txt").read_text()
    assert "uncalibrated" in text and "documented defaults" in text and "fourdmesh calibrate" in text
    assert "79.4 C (175 F)" in text  # the triggering recipe from the profile
    rep = json.loads((out / "report.json").read_text())
    assert rep["counts"]["edges"] == len(res.flat.edges)
    assert rep["estimate"]["time_s"] == pytest.approx(res.estimate.time_s, abs=0.1)
    gcode = (out / "pattern.gcode").read_text().splitlines()
    assert gcode == res.gcode


def test_a_failure_while_writing_leaves_outdir_as_it_was(profile, tmp_path, monkeypatch):
    make, opts = SHRINK_CASES["cap"]
    res = design("cap", make(), profile, **opts)
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.txt").write_text("old report\n")
    import fourdmesh.pattern.preview

    def broken(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fourdmesh.pattern.preview, "svg_text", broken)
    with pytest.raises(OSError):
        write_outputs(res, out)
    assert [p.name for p in out.iterdir()] == ["report.txt"]
    assert (out / "report.txt").read_text() == "old report\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_pattern_json_blocks_match_the_pattern(profile):
    make, opts = SHRINK_CASES["dome"]
    res = design("dome", make(), profile, **opts)
    pj = pattern_json(res)
    for row in pj["edges"][:20]:
        e = row["index"]
        assert row["l0_mm"] == pytest.approx(res.flat.flat_length_mm[e], abs=1e-4)
        assert row["feasible"] == bool(res.pattern.feasible[e])
        for b in row["blocks"]:
            assert b["layers"] == [0, res.pattern.n_layers]


# -- the CLI ---------------------------------------------------------------------------------

def run_cli(args, capsys):
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse's own refusals (exit 2, one line by OneLineParser)
        rc = exc.code
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


BAD_FILES = sorted(p.name for p in (DATA / "bad").iterdir())


@pytest.mark.parametrize("method", ["shrinkage", "bending"])
@pytest.mark.parametrize("name", BAD_FILES)
def test_bad_surfaces_exit_2_with_one_line_and_write_nothing(name, method, tmp_path, capsys):
    out = tmp_path / "out"
    rc, stdout, err = run_cli(["design", str(DATA / "bad" / name), "--method", method, "-o", str(out)], capsys)
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("fourdmesh: ")
    assert name in err
    assert "Traceback" not in err and "shrinkage method" not in err  # the words fit both methods
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def _write_mesh(surface, path):
    import trimesh

    trimesh.Trimesh(surface.vertices, surface.faces, process=False).export(path)
    return str(path)


@pytest.mark.parametrize("method", ["shrinkage", "bending"])
def test_a_surface_too_big_for_the_bed_is_refused_before_its_toolpaths(method, tmp_path, capsys):
    # 0.8 m given in metres: 800 mm against the Stacker's 500 x 300 printable area. (Without
    # --pieces 1, design now cuts it into pieces that fit: tests/test_pieces*.py.)
    path = _write_mesh(samples.plane(size_mm=0.8, n=6), tmp_path / "plane.stl")
    out = tmp_path / "out"
    rc, _, err = run_cli(["design", path, "--units", "m", "--method", method, "--pieces", "1", "-o", str(out)],
                         capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "prints at most 500 x 300 mm" in err and "the pattern is about " in err
    assert not out.exists()


def test_bad_paths_and_values_exit_2_with_one_line_and_write_nothing(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not a mesh\n")
    (tmp_path / "afile").write_text("")
    (tmp_path / "folder").mkdir()
    cases = [
        (["design", str(tmp_path / "folder")], "is a folder"),
        (["design", str(tmp_path / "notes.txt")], "unsupported format '.txt'"),
        (["design", "sample:cap", "--faces", "0"], "--faces must be at least 2"),
        (["design", "sample:cap", "--method", "bending", "--net-spacing", "0"], "--net-spacing must be a positive"),
        (["design", "sample:cap", "--units", "furlong"], "invalid choice: 'furlong'"),
        (["design", "sample:cap", "--units", "cm"], "built-in samples are in mm"),
        (["design", "sample:cap", "-o", str(tmp_path / "afile")], "exists and is not a folder"),
        (["design", "sample:cap", "-o", str(tmp_path / "afile" / "out")], "is not a folder"),
    ]
    for args, words in cases:
        if "-o" not in args:
            args = [*args, "-o", str(tmp_path / "out")]
        rc, _, err = run_cli(args, capsys)
        assert rc == 2, (args, err)
        assert len(err.strip().splitlines()) == 1 and words in err, (args, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "folder", "notes.txt"]
    assert (tmp_path / "afile").read_text() == ""


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc, where nothing can be created")
def test_an_unwritable_outdir_is_refused_before_the_design_runs(capsys, monkeypatch):
    import fourdmesh.design

    def must_not_run(*a, **k):
        raise AssertionError("the design ran although its outputs cannot be written")

    monkeypatch.setattr(fourdmesh.design, "run_design", must_not_run)
    # /proc refuses new entries even to root (a chmod 555 folder would not stop root).
    rc, stdout, err = run_cli(["design", "sample:cap", "-o", "/proc/self/fourdmesh-out"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "cannot write outputs there" in err
    assert stdout == ""


@pytest.mark.parametrize("args, words", [
    (["sample:teapot"], "unknown sample"),
    (["sample:cap", "--beam-width", "1"], "beam-width"),
    (["sample:cap", "--edge-length", "-3"], "edge-length"),
    (["sample:cap", "--profile", "no_such_printer"], "unknown profile"),
    (["missing.stl"], "no such file"),
    (["sample:cap", "--calibration", "/nonexistent/cal.yaml"], "cal.yaml"),
    (["sample:cap", "--net-spacing", "20"], "--method shrinkage"),
    (["sample:cap", "--method", "bending", "--faces", "200"], "--method bending"),
])
def test_bad_options_exit_2_with_one_line(args, words, tmp_path, capsys):
    out = tmp_path / "out"
    rc, _, err = run_cli(["design", *args, "-o", str(out)], capsys)
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and words in err
    assert not out.exists()


def test_infeasible_design_writes_the_report_but_no_gcode_unless_allowed(tmp_path, capsys):
    import trimesh

    cap = samples.spherical_cap(radius_mm=60.0, half_angle_rad=1.0, n=16)
    path = tmp_path / "cap.stl"
    trimesh.Trimesh(cap.vertices, cap.faces, process=False).export(path)
    # Short beams on a 57-degree cap: the joints leave too little room for the actuators it needs.
    args = ["design", str(path), "--edge-length", "20", "--beam-height", "1", "-o"]
    out = tmp_path / "out"
    rc, stdout, err = run_cli([*args, str(out)], capsys)
    assert rc == 2
    assert "cannot reach their target" in err and len(err.strip().splitlines()) == 1
    # An infeasible design is predicted too (its actuators at what they can reach): how far off it lands.
    assert sorted(p.name for p in out.iterdir()) == ["pattern.json", "predicted.obj", "preview.svg", "report.json",
                                                     "report.txt", "simulation.json"]
    assert "INFEASIBLE" in (out / "report.txt").read_text()
    rep = json.loads((out / "report.json").read_text())
    row = rep["feasibility"]["infeasible_edges"][0]
    assert row["required"] > row["available"]
    assert 'id="infeasible"' in (out / "preview.svg").read_text()
    rc, stdout, err = run_cli([*args, str(out), "--allow-infeasible", "--json", "--no-simulate"], capsys)
    assert rc == 0, err
    assert (out / "pattern.gcode").is_file()
    parsed = json.loads(stdout)
    assert parsed["report"]["feasibility"]["infeasible_count"] > 0
    # A rerun that is refused again removes the G-code it no longer describes.
    rc, _, _ = run_cli([*args, str(out), "--no-simulate"], capsys)
    assert rc == 2 and not (out / "pattern.gcode").exists()


def test_cli_design_of_a_sample_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "dome"
    rc, stdout, err = run_cli(["design", "sample:dome", "--beam-height", "1", "--no-simulate", "-o", str(out)], capsys)
    assert rc == 0, err
    assert "print time" in stdout and "wrote" in stdout
    assert (out / "pattern.gcode").stat().st_size > 1000
    # The dome fits at the default (shortest) beam length, within the 2 % fidelity bound; the
    # report says which limit decided and how far the beams stray from the surface.
    rep = json.loads((out / "report.json").read_text())
    tried = rep["stage_info"]["edge_length_search"]
    assert len(tried) == 1 and tried[0]["infeasible"] == 0
    assert rep["counts"]["edges"] == tried[0]["edges"]
    fid, density = rep["stage_info"]["fidelity"], rep["stage_info"]["density"]
    assert density["decided_by"] == "shortest beam" and density["ok"]
    assert 0 < fid["max_mm"] <= density["max_deviation_mm"] == pytest.approx(0.02 * fid["diagonal_mm"])
    assert tried[0]["deviation_mm"] == pytest.approx(fid["max_mm"], abs=1e-3)


# -- bending ---------------------------------------------------------------------------------

def test_bending_default_spacing_is_the_finest_feasible_net(profile, tmp_path, capsys):
    # Without --net-spacing the search starts at the finest net the needed bend per mm of
    # actuator room allows and coarsens it until every edge is feasible (within the bound).
    out = tmp_path / "cap"
    rc, stdout, err = run_cli(["design", "sample:cap", "--method", "bending", "--no-simulate", "-o", str(out)], capsys)
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    tried = rep["stage_info"]["net_spacing_search"]
    assert tried[-1]["infeasible"] == 0 and all(t["infeasible"] > 0 for t in tried[:-1])
    assert [t["edge_length_mm"] for t in tried] == sorted(t["edge_length_mm"] for t in tried)
    assert rep["stage_info"]["chebyshev"]["spacing_mm"] == pytest.approx(tried[-1]["edge_length_mm"])
    assert rep["counts"]["edges"] == tried[-1]["edges"] and rep["feasibility"]["feasible"]
    assert rep["stage_info"]["density"]["decided_by"] == "actuator room"
    assert tried[-1]["deviation_mm"] <= rep["stage_info"]["density"]["max_deviation_mm"]
    assert (out / "pattern.gcode").stat().st_size > 1000
    # The sphere cap bends one way only: every actuator has its constraint on top.
    g = rep["geometry"]
    assert g["convex_actuators"] > 0 and g["concave_actuators"] == 0 and g["concave_edges"] == 0


def test_bending_saddle_has_convex_and_concave_actuators_on_opposite_sides(profile):
    res = design("bending saddle", samples.saddle(size_mm=100.0, height_mm=12.0, n=40), profile,
                 method="bending", net_spacing_mm=25.0)
    pat = res.pattern
    n, k = pat.n_layers, pat.params["actuator_layers"]
    assert n == round(4.0 / pat.layer_height_mm) and 0 < k < n
    acts = [b for b in pat.blocks if b.kind is BlockKind.ACTUATOR]
    theta = res.flat.bend_angle_rad
    below = {b.edge for b in acts if b.layers == (0, k)}
    above = {b.edge for b in acts if b.layers == (n - k, n)}
    assert below and above and not below & above
    assert all(theta[e] > 0 for e in below) and all(theta[e] < 0 for e in above)
    # Actuator lengths are theta_b / theta for the one layer count of the whole mesh.
    t = pat.params["theta_rad_per_mm"]
    from shapely.geometry import Polygon

    for b in acts:
        # The mean length of its lengthwise lines (a mitred end reaches further along the beam).
        if pat.feasible[b.edge]:
            assert Polygon(b.outline).area / pat.beam_width_mm == pytest.approx(abs(theta[b.edge]) / t, rel=1e-6)
    # Bottom and top layers both carry actuator lines (convex below, concave above) and
    # constraint lines (concave below, convex above).
    for layer in (res.toolpaths.layers[0], res.toolpaths.layers[-1]):
        kinds = {p.kind for p in layer.paths if p.extrude}
        assert {BlockKind.ACTUATOR, BlockKind.CONSTRAINT} <= kinds
    # ... and so does the G-code text, layer by layer: actuator lines on the bottom k layers
    # (convex edges) and on the top k (concave), none in the layers between.
    types_by_layer: dict[int, set] = {}
    layer = -1
    for line in res.gcode:
        if line.startswith(";LAYER:"):
            layer = int(line.split(":")[1])
        elif line.startswith(";TYPE:") and layer >= 0:
            types_by_layer.setdefault(layer, set()).add(line.split(":")[1])
    assert len(types_by_layer) == n
    assert {"actuator", "constraint"} <= types_by_layer[0] and {"actuator", "constraint"} <= types_by_layer[n - 1]
    assert k < n - k  # this saddle needs 8 of 20 layers
    for middle in range(k, n - k):
        assert "actuator" not in types_by_layer[middle] and "constraint" in types_by_layer[middle]
    assert res.feasible
    moves = gcode_moves(res.gcode)
    printing = (moves[:, 3] > 0) & (moves[:, 4] > 0)
    assert len(np.unique(np.round(moves[printing, 2], 4))) == n
    xmin, ymin, xmax, ymax = profile.printable_xy_mm
    assert moves[printing, 0].min() >= xmin and moves[printing, 0].max() <= xmax
    assert moves[printing, 1].min() >= ymin and moves[printing, 1].max() <= ymax


def test_bending_plane_needs_no_actuators(profile):
    res = design("bending plane", samples.plane(size_mm=120.0, n=20), profile, method="bending",
                 net_spacing_mm=30.0)
    kinds = {b.kind for b in res.pattern.blocks}
    assert BlockKind.ACTUATOR not in kinds and BlockKind.CONSTRAINT not in kinds
    assert BlockKind.POROUS in kinds
    assert res.feasible
    assert res.pattern.params["porous_edges"] == len(res.flat.edges)


def test_progress_reports_every_stage_in_order_and_times_it(profile):
    from fourdmesh.design import stage_names

    seen = []
    res = run_design(samples.plane(size_mm=100.0, n=10), DesignOptions(method="bending", net_spacing_mm=30.0),
                     profile, progress=lambda stage, i, n: seen.append((stage, i, n)))
    names = stage_names("bending")
    assert seen == [(s, i, len(names)) for i, s in enumerate(names)] + [("done", len(names), len(names))]
    assert list(res.timings) == names and all(t >= 0 for t in res.timings.values())


def test_progress_bar_draws_on_a_terminal_only():
    import io

    from fourdmesh.cli.design import ProgressBar

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        bar = ProgressBar(stream)
        bar("decimate", 1, 4)
        bar.close()  # an error mid-way ends the bar's line before the message
    assert "[######" in tty.getvalue() and "1/4 decimate" in tty.getvalue() and tty.getvalue().endswith("\n")
    assert pipe.getvalue() == ""


def test_a_recorded_calibration_drives_the_design_and_the_report(profile):
    from fourdmesh import calibration as cal
    from fourdmesh.report import format_report

    measured = {0.1: 0.80, 0.15: 0.76, 0.2: 0.84, 0.25: 0.88, 0.3: 0.91}  # best at 0.15 mm here
    _, coupons = cal.shrinkage_coupons(profile, copies=1)
    items = [f"{c.id}={2 * c.passive_end_mm + measured[c.spec.layer_height_mm] * c.actuator_length_mm:.4f}"
             for c in coupons.ordered()]
    cal.record_measurements(profile, "shrinkage", cal.parse_assignments(coupons, items), coupon_set=coupons)
    make, opts = SHRINK_CASES["dome"]
    res = run_design(make(), DesignOptions(**opts, simulate=False), profile)
    choice = cal.shrinkage_choice(profile)
    assert choice.calibrated and choice.layer_height_mm == 0.15
    assert res.pattern.params["alpha"] == pytest.approx(choice.alpha)
    assert res.pattern.layer_height_mm == 0.15 and res.pattern.n_layers == round(BEAM_H / 0.15)
    l0, l1 = res.flat.flat_length_mm, res.flat.target_length_mm
    np.testing.assert_allclose(res.pattern.actuator_length_mm, (l0 - l1) / (1 - choice.alpha), rtol=1e-9)
    text = format_report(res.report())
    assert "not calibrated" not in text and choice.source in text


def overlapping_pairs(pattern, tol_mm2=1e-6):
    """Pairs of blocks on a common layer whose outlines overlap by more than ``tol_mm2``."""
    import shapely

    polys = np.array([shapely.Polygon(b.outline) for b in pattern.blocks])
    assert shapely.is_valid(polys).all()
    a, b = shapely.STRtree(polys).query(polys, predicate="intersects")
    out = []
    for i, j in zip(a[a < b], b[a < b]):
        bi, bj = pattern.blocks[i], pattern.blocks[j]
        if bi.layers[0] < bj.layers[1] and bj.layers[0] < bi.layers[1]:
            if shapely.area(shapely.intersection(polys[i], polys[j])) > tol_mm2:
                out.append((bi.kind.value, bi.edge, bi.vertex, bj.kind.value, bj.edge, bj.vertex))
    return out


@pytest.mark.parametrize("case", ["cap", "saddle", "bending saddle"])
def test_no_area_is_printed_twice(case, profile):
    if case == "bending saddle":
        res = design(case, samples.saddle(size_mm=100.0, height_mm=12.0, n=40), profile,
                     method="bending", net_spacing_mm=25.0)
    else:
        make, opts = SHRINK_CASES[case]
        res = design(case, make(), profile, **opts)
    # Only an infeasible edge (beams at a very acute angle) may overlap its neighbours.
    bad = set(res.pattern.infeasible_edges.tolist())
    clashes = [c for c in overlapping_pairs(res.pattern) if c[1] not in bad and c[4] not in bad]
    assert clashes == []


def test_the_reported_estimate_is_the_estimate_of_the_written_gcode(profile):
    from fourdmesh.fabrication.estimate import estimate_lines

    make, opts = SHRINK_CASES["cap"]
    res = design("cap", make(), profile, **opts)
    again = estimate_lines(res.gcode, profile)
    assert res.estimate.time_s == pytest.approx(again.time_s, rel=1e-6)
    assert res.estimate.filament_mm == pytest.approx(again.filament_mm, rel=1e-6)
    assert res.estimate.layers == again.layers == res.pattern.n_layers


def test_bed_extent_matches_the_gcode_part_extent(profile):
    from fourdmesh.fabrication.gcode import part_extent

    make, opts = SHRINK_CASES["saddle"]
    res = design("saddle", make(), profile, **opts)
    np.testing.assert_allclose(res.stage_info["placement"]["bed_extent_mm"], part_extent(res.toolpaths)[:4])


def test_orient_for_bed_turns_a_pattern_that_only_fits_turned(profile):
    from fourdmesh.design import orient_for_bed
    from fourdmesh.pattern.model import FlatMesh

    # A 480 x 60 mm strip at 35 degrees: 417 x 324 mm as laid, too tall for the 300 mm bed.
    t = np.radians(35.0)
    corners = np.array([[0, 0], [480, 0], [480, 60], [0, 60]], dtype=float)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    verts = corners @ rot.T
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    flat = FlatMesh("shrinkage", verts, edges, np.full(4, 1.0), np.zeros(4))
    turned, angle = orient_for_bed(flat, profile, 7.3)
    size = np.ptp(turned.vertices, axis=0)
    np.testing.assert_allclose(sorted(size), [60.0, 480.0], atol=1e-6)
    assert size[0] > size[1]  # the long side along the bed's long side (x)
    np.testing.assert_allclose(turned.flat_length_mm, flat.flat_length_mm)  # a rigid turn
    assert np.cos(angle + t) == pytest.approx(1.0, abs=1e-9) or np.cos(angle + t) == pytest.approx(-1.0, abs=1e-9)


def test_report_names_the_geometry_figures_of_each_method(profile):
    from fourdmesh.report import format_report

    bend = design("bending saddle", samples.saddle(size_mm=100.0, height_mm=12.0, n=40), profile,
                  method="bending", net_spacing_mm=25.0)
    rep = bend.report()
    g = rep["geometry"]
    n, k = bend.pattern.n_layers, bend.pattern.params["actuator_layers"]
    acts = [b for b in bend.pattern.blocks if b.kind is BlockKind.ACTUATOR]
    assert g["convex_actuators"] == sum(b.layers == (0, k) for b in acts) > 0
    assert g["concave_actuators"] == sum(b.layers == (n - k, n) for b in acts) > 0
    assert g["curvature_limit_per_mm"] == 0.022 and g["exceeds_curvature_limit"] is False
    text = format_report(rep)
    assert f"{g['convex_actuators']} convex (constraint on top)" in text
    assert "within the bending limit 0.022/mm" in text

    make, opts = SHRINK_CASES["cap"]
    shrink = design("cap", make(), profile, **opts)
    rep = shrink.report()
    dec = shrink.stage_info["decimate"]
    assert rep["geometry"]["outline_deviation_mm"] == dec["outline_deviation_mm"] > 0
    text = format_report(rep)
    assert f"decimated {dec['faces_before']} -> {dec['faces_after']} triangles" in text
    assert f"outline deviation {dec['outline_deviation_mm']:.2f} mm" in text


def test_a_surface_beyond_the_bending_limit_is_flagged_in_the_report(profile):
    from fourdmesh.report import format_report

    # R = 35 mm: curvature 0.029/mm, beyond the paper's 0.022/mm.
    res = run_design(samples.spherical_cap(35.0, 0.8, n=20),
                     DesignOptions(method="bending", net_spacing_mm=12.0, beam_height_mm=BEAM_H, simulate=False),
                     profile)
    rep = res.report()
    assert rep["geometry"]["exceeds_curvature_limit"] is True
    assert rep["geometry"]["max_principal_curvature_per_mm"] == pytest.approx(1 / 35.0, rel=0.05)
    curved = [r for r in rep["feasibility"]["infeasible_edges"] if r["reason"].startswith("curvature")]
    assert curved and not res.feasible
    for r in curved:  # needs more bend than theta gives over the edge's free length
        assert r["required"] / res.flat.target_length_mm[r["edge"]] > 0.022
    assert "BEYOND the bending limit 0.022/mm" in format_report(rep)
