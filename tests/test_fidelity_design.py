"""Issue 15 end to end: feasible and faithful designs, or one line saying what limit stops them."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from fourdmesh.pattern import actuate
from fourdmesh.mesh import samples
from fourdmesh.cli import main
from fourdmesh.pattern.density import DesignRefused
from fourdmesh.design import DesignOptions, run_design
from fourdmesh.profile import load_profile


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def run_cli(argv, capsys):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def _stl(surface, path):
    import trimesh

    trimesh.Trimesh(surface.vertices, surface.faces, process=False).export(path)
    return str(path)


# In one piece (shrinkage splits it into pieces by itself: tests/test_pieces.py covers that).
@pytest.mark.parametrize("method, limit", [("shrinkage", r"max-deviation|alpha|fidelity bound"), ("bending", r"curves up to .*beyond")])
def test_a_dome_of_radius_40_is_refused_by_both_methods_naming_the_limit(method, limit, tmp_path, capsys):
    path = _stl(samples.dome(radius_mm=40.0, height_mm=25.0, n=20), tmp_path / "dome40.stl")
    out = tmp_path / "out"
    rc, _, err = run_cli(["design", path, "--method", method, "--beam-height", "1", "--pieces", "1",
                          "-o", str(out)], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert re.search(limit, err), err
    assert not out.exists() or not any(out.iterdir())  # nothing half-written


def test_a_sixty_degree_cap_is_feasible_and_faithful_in_one_piece(profile):
    cap = samples.spherical_cap(100.0, math.radians(60), n=16)
    res = run_design(cap, DesignOptions(beam_height_mm=1.0, simulate=False), profile)
    pat, flat = res.pattern, res.flat
    assert res.feasible and res.verdict.ok
    fid = res.stage_info["fidelity"]
    assert fid["max_pct_of_diagonal"] <= 2.0
    # The end-to-end check: every edge's actuator (mean line length) shrinks it to its 3D length.
    from shapely.geometry import Polygon

    alpha = pat.params["alpha"]
    printed = np.zeros(len(flat.edges))
    for b in pat.blocks:
        if b.kind.value == "actuator":
            printed[b.edge] = Polygon(b.outline).area / pat.beam_width_mm
    v3 = flat.vertices_3d
    l3d = np.linalg.norm(v3[flat.edges[:, 1]] - v3[flat.edges[:, 0]], axis=1)
    after = flat.flat_length_mm - (1 - alpha) * printed
    assert np.abs(after - l3d).max() / l3d.min() < 0.005
    ratio = flat.flat_length_mm / l3d
    assert ratio.min() == pytest.approx(1.0, abs=1e-9) and ratio.min() >= 1.0 - 1e-12  # turned on the bed: round-off
    # The conformal map alone could not: the layout spent the budget.
    lay = res.stage_info["layout"]
    assert lay["conformal_infeasible"] > 0 and lay["infeasible"] == 0
    # The room is most of each beam (issue: >= 70 % on average at the default density).
    room = actuate.room_mm(pat) / flat.flat_length_mm
    assert room.mean() >= 0.70


def test_the_deviation_a_refusal_asks_for_is_enough(profile):
    dome = samples.dome(n=10)
    with pytest.raises(DesignRefused) as exc:
        run_design(dome, DesignOptions(beam_height_mm=1.0, max_deviation="0.5", simulate=False), profile)
    verdict = exc.value.verdict
    assert not verdict.ok and verdict.decided_by == "fidelity bound"
    assert verdict.needed_deviation_mm > verdict.max_deviation_mm == 0.5
    asked = re.search(r"--max-deviation (\S+%)", str(exc.value)).group(1)
    res = run_design(dome, DesignOptions(beam_height_mm=1.0, max_deviation=asked, simulate=False), profile)
    assert res.feasible and res.stage_info["fidelity"]["max_mm"] <= res.stage_info["density"]["max_deviation_mm"]
    # The search never took a length whose deviation is beyond the bound.
    rows = res.stage_info["edge_length_search"]
    assert rows[-1]["deviation_mm"] <= res.stage_info["density"]["max_deviation_mm"]


def test_the_report_says_room_margin_fidelity_and_the_deciding_limit(profile, tmp_path, capsys):
    out = tmp_path / "out"
    rc, _, err = run_cli(["design", "sample:saddle", "--beam-height", "1", "--no-simulate", "-o", str(out)], capsys)
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    room, fid = rep["room"], rep["fidelity"]
    assert len(room["per_edge_mm"]) == rep["counts"]["edges"]
    assert 0 < room["fraction_min"] <= room["fraction_mean"] < 1 and room["worst_margin"] >= 0
    assert fid["measure"] == "hausdorff" and fid["max_mm"] <= fid["bound_mm"] and fid["decided_by"]
    assert rep["layout"]["worst_ratio"] <= 1.0
    text = (out / "report.txt").read_text()
    for words in ("actuator room:", "worst margin", "shrink-budget layout:", "fidelity: Hausdorff", "decided by"):
        assert words in text


def test_a_default_length_too_coarse_for_the_bound_searches_shorter_beams(profile):
    """bunny_back at the default 25 mm beams is feasible but 3.1 % off; shorter beams are both feasible
    and within 2 %, so a refusal saying no length is both would be false (QA sweep, issue 15)."""
    from pathlib import Path

    path = Path(__file__).parent / "data" / "bunny_back.stl"
    res = run_design(str(path), DesignOptions(simulate=False), profile)
    tries = res.verdict.tries
    assert res.feasible and res.verdict.ok and res.verdict.decided_by == "fidelity bound"
    assert tries[0].infeasible == 0 and tries[0].deviation_pct > 2.0  # the default length alone is refused
    assert tries[-1].length_mm < tries[0].length_mm and tries[-1].deviation_pct <= 2.0
    fid = res.stage_info["fidelity"]
    assert fid["max_pct_of_diagonal"] <= 2.0 and fid["max_mm"] == pytest.approx(tries[-1].deviation_mm)


@pytest.mark.parametrize("opts", [{"faces": 2}, {"edge_length_mm": 1e9}])
def test_a_given_density_reports_the_beams_it_made_not_the_number_typed(opts, profile):
    """QA: --faces 2 was reported as 'beam length 0.0 mm', --edge-length 1e9 as 1000000000.0 mm."""
    cap = samples.spherical_cap(100.0, math.radians(40), n=12)
    res = run_design(cap, DesignOptions(simulate=False, **opts), profile)
    flat = res.flat
    mean = float(np.linalg.norm(flat.vertices_3d[flat.edges[:, 1]] - flat.vertices_3d[flat.edges[:, 0]], axis=1).mean())
    assert res.verdict.decided_by == "given" and res.verdict.chosen_mm == pytest.approx(mean)
    assert f"beam length {mean:.1f} mm" in res.verdict.message
    assert 10.0 < mean < 200.0


def test_the_summary_says_how_far_the_beams_are_and_when_beyond_the_bound(tmp_path, capsys):
    rc, out, _ = run_cli(["design", "sample:cap", "--faces", "2", "-o", str(tmp_path / "o")], capsys)
    rep = json.loads((tmp_path / "o" / "report.json").read_text())["fidelity"]
    assert rc == 0 and rep["max_mm"] > rep["bound_mm"]
    assert f"beams {rep['max_mm']:.2f} mm ({rep['max_pct_of_diagonal']:.2f} % of the diagonal) from the surface -- " \
           f"BEYOND --max-deviation {rep['bound_mm']:.2f} mm" in out
