"""Designs in pieces: a chair seat larger than the Stacker S4's bed, both methods."""

import json

import numpy as np
import pytest
from shapely.geometry import Polygon
from shapely.ops import unary_union

from fourdmesh.mesh import samples
from fourdmesh.cli import main
from fourdmesh.design import DesignOptions, run_design
from fourdmesh.errors import UserError
from fourdmesh.fabrication.safety import limits_from_profile, scan_safety
from fourdmesh.pieces.labels import read_label, tally, top_layer_marks
from fourdmesh.pieces.design import TooLarge, bookkeeping, design, design_pieces, edge_pieces
from fourdmesh.pieces.outputs import write_pieces
from fourdmesh.profile import load_profile
from fourdmesh.mesh.surface import Surface

THIN = 0.4  # mm beam height: two layers keep the G-code small; the geometry is the same
# The prediction of the shape is tested on its own (tests/test_simulate*.py) and, for pieces, by
# test_small_pieces_share_a_bed; elsewhere here it would cost more than everything else.
NO_SIM = {"simulate": False}


def chair_seat(width_mm=420.0, depth_mm=400.0, rise_mm=30.0, dip_mm=20.0, n=16) -> Surface:
    """An ergonomic seat: sides rising across its width, a dip front to back (a saddle-like patch)."""
    uv, faces = samples._grid(n, n)
    x, y = (uv[:, 0] - 0.5) * width_mm, (uv[:, 1] - 0.5) * depth_mm
    z = rise_mm * (2 * x / width_mm) ** 2 - dip_mm * (2 * y / depth_mm) ** 2
    return Surface(np.column_stack([x, y, z]), faces, f"chair seat {width_mm:g} x {depth_mm:g}")


@pytest.fixture(scope="module")
def s4():
    return load_profile("stacker_s4")


@pytest.fixture(scope="module", params=["shrinkage", "bending"])
def chair(request, s4):
    # The bending search picks the finest net within the bound (14.6 mm here: 1,600 beams);
    # a 45 mm net keeps the test small, and is still held to the bound below.
    # The shrinkage length is the one the search picks for this seat (tests/bench/test_bench_pieces.py
    # runs the searches); given, the test skips the one-piece search before the split.
    spacing = {"net_spacing_mm": 45.0} if request.param == "bending" else {"edge_length_mm": 48.5}
    height = THIN if request.param == "shrinkage" else 2 * THIN  # a bending beam needs constraint layers
    options = DesignOptions(method=request.param, beam_height_mm=height, **spacing, **NO_SIM)
    if request.param == "shrinkage":  # its one-piece refusal is test_one_piece_is_refused_as_too_large's
        return design_pieces(chair_seat(), options, s4, reason="too large for the bed")
    return design(chair_seat(), options, s4)  # one piece first: refused as too large, then the split


@pytest.fixture(scope="module")
def fine_net(s4):
    """A bending net as fine as the chair's (14.6 mm): every cut beam is all actuator, so no label
    fits on it and they go on tabs. A smaller seat of the same curvature keeps it quick."""
    seat = chair_seat(width_mm=200.0, depth_mm=150.0, rise_mm=7.0, dip_mm=3.0, n=10)
    return design(seat, DesignOptions(method="bending", beam_height_mm=2 * THIN, net_spacing_mm=14.6, **NO_SIM),
                  s4, pieces=2)


def test_one_piece_is_refused_as_too_large(chair):
    if chair.method == "bending":
        assert "prints at most" in chair.reason  # the one-piece design's TooLarge, as design() caught it
    with pytest.raises(TooLarge, match="prints at most"):
        run_design(chair_seat(width_mm=600.0, depth_mm=400.0, n=4), DesignOptions(beam_height_mm=THIN,
                   edge_length_mm=80.0, **NO_SIM), load_profile("stacker_s4"))


def test_chair_is_designed_in_feasible_pieces_on_the_bed(chair, s4):
    assert chair.partition.n_pieces >= 2
    limits = limits_from_profile(s4)
    x0, y0, x1, y1 = s4.printable_xy_mm
    for pc in chair.pieces:
        res = pc.result
        assert res.feasible, f"{pc.name}: {int((~res.pattern.feasible).sum())} infeasible edges"
        assert list(scan_safety(res.gcode, limits)) == []
        bx0, by0, bx1, by1 = res.stage_info["placement"]["bed_extent_mm"]
        assert x0 - 1e-6 <= bx0 and bx1 <= x1 + 1e-6 and y0 - 1e-6 <= by0 and by1 <= y1 + 1e-6
        # vertices_3d are the input surface's coordinates: every piece lies on the seat z(x, y).
        v = res.pattern.flat.vertices_3d
        z = 30.0 * (2 * v[:, 0] / 420.0) ** 2 - 20.0 * (2 * v[:, 1] / 400.0) ** 2
        assert np.abs(v[:, 2] - z).max() < 2.0


def test_the_pieces_together_are_within_the_fidelity_bound(chair):
    from fourdmesh.pattern.fidelity import max_deviation_mm

    bound = max_deviation_mm(None, chair.method, chair_seat().vertices)  # the whole surface's
    assert chair.bound_mm == pytest.approx(bound)
    assert chair.fidelity.max_mm <= bound


def test_a_cap_too_curved_for_one_piece_is_feasible_in_pieces(s4):
    """sample cap R 100 mm, 1.2 rad: one piece needs alpha <= 0.63 (the S4 gives 0.78) at every
    length within the bound (density.DesignRefused); two pieces, each with its own map, fit."""
    cap = samples.spherical_cap(radius_mm=100.0, half_angle_rad=1.2, n=12)
    # A tight bound: the first length tried (the default, 25 mm, 0.78 % off) strays beyond it, so the
    # search must go on to shorter beams (what one length per search missed on a cow's head).
    res = design_pieces(cap, DesignOptions(beam_height_mm=THIN, max_deviation="0.7%", **NO_SIM), s4)
    assert "beyond the fidelity bound" in res.tried[0] and res.tried[0].startswith("25.0 mm")
    assert res.length_mm < 25.0 and len(res.tried) >= 2
    assert res.partition.n_pieces >= 2 and res.feasible
    assert res.fidelity.max_mm <= res.bound_mm == pytest.approx(0.007 * np.linalg.norm(np.ptp(cap.vertices, axis=0)))
    assert res.max_mismatch < 0.005
    assert all(all(p.label_fits.values()) for p in res.pieces)
    # One piece at the very beam length the pieces use: edges that cannot reach their target.
    one = run_design(cap, DesignOptions(beam_height_mm=THIN, edge_length_mm=res.length_mm, allow_infeasible=True,
                                        **NO_SIM), s4)
    assert (~one.pattern.feasible).sum() > 0.1 * len(one.pattern.flat.edges)


def test_every_edge_once_whole_or_as_two_labelled_halves(chair):
    book = bookkeeping(chair)
    assert book["missing"] == 0 and book["more"] == 0
    assert book["halves"] == len(chair.joins) > 0
    assert book["whole"] + book["halves"] == book["edges"]
    assert book["halves_labelled_alike"]
    labels = [j.label for j in chair.joins]
    assert sorted(labels) == list(range(1, len(labels) + 1))
    for j in chair.joins:
        assert j.a[0] != j.b[0]
        ea = chair.pieces[j.a[0]].edge_of_whole[j.a[1]]
        eb = chair.pieces[j.b[0]].edge_of_whole[j.b[1]]
        assert ea == eb


def test_halves_reach_the_same_length_after_triggering(chair):
    """l0 - (1 - alpha) * l of each half, from the printed actuator blocks, within 0.5 %."""
    for j in chair.joins:
        a, b = j.length_after_mm
        assert abs(a - b) / min(a, b) < 0.005
        assert abs(a - j.target_mm) / j.target_mm < 0.005
    assert chair.max_mismatch < 0.005


def test_half_beams_lie_on_the_pieces_side_of_the_centre_line(chair):
    for pc in chair.pieces:
        pat = pc.result.pattern
        flat = pat.flat
        for e in np.flatnonzero(pc.cut):
            p0, p1 = flat.vertices[flat.edges[e]]
            u = (p1 - p0) / np.linalg.norm(p1 - p0)
            nrm = np.array([-u[1], u[0]])
            offs = np.concatenate([(b.outline - p0) @ nrm for b in pat.blocks if b.edge == e])
            # All on one side, at most half the beam out; and the faces of the piece on that side.
            side = np.sign(offs[np.abs(offs) > 1e-6][0])
            assert (offs * side >= -1e-6).all() and (offs * side).max() <= pat.beam_width_mm / 2 + 1e-6


def _read_labels_back(res, s4) -> int:
    """Every join label read from the G-code, on its half beam or its tab; returns how many tabs."""
    tabs = 0
    for pc in res.pieces:
        pat = pc.result.pattern
        z = (pat.params["label_layer"] + 1) * pat.layer_height_mm
        marks = top_layer_marks(pc.result.gcode, z)
        offset = np.array(pc.result.stage_info["placement"]["offset_mm"])
        on_tabs = pat.params.get("label_tabs", {})
        tabs += len(on_tabs)
        assert pc.labels and all(pc.label_fits.values()), pc.name  # every label printed
        for e, label in pc.labels.items():
            p0, p1 = pat.flat.vertices[pat.flat.edges[e]] + offset
            # On its tab, or on its own half beam (a neighbour's marks near a joint are not its).
            region = (np.asarray(on_tabs[str(e)]) + offset if str(e) in on_tabs else
                      unary_union([Polygon(np.asarray(b.outline) + offset) for b in pat.blocks
                                   if b.edge == e and b.layers[0] == 0]))
            assert read_label(marks, p0, p1, s4, pat.beam_width_mm / 2, region=region) == label, (pc.name, e)
        # Nothing else is printed on the label layer: every mark read belongs to one label.
        assert len(marks) == sum(len(tally(lab)) for lab in pc.labels.values())
    return tabs


def test_labels_read_back_from_the_gcode(chair, s4):
    _read_labels_back(chair, s4)


def test_labels_on_a_fine_bending_net_go_on_tabs(fine_net, s4):
    from fourdmesh.calibration.coupons import dot_size_mm

    assert fine_net.feasible
    assert _read_labels_back(fine_net, s4) >= 0.8 * sum(len(p.labels) for p in fine_net.pieces)
    line = s4.process.line_width_mm
    limits = limits_from_profile(s4)
    x0, y0, x1, y1 = s4.printable_xy_mm
    for pc in fine_net.pieces:
        pat = pc.result.pattern
        assert list(scan_safety(pc.result.gcode, limits)) == []
        bx0, by0, bx1, by1 = pc.result.stage_info["placement"]["bed_extent_mm"]
        assert x0 - 1e-6 <= bx0 and bx1 <= x1 + 1e-6 and y0 - 1e-6 <= by0 and by1 <= y1 + 1e-6
        others = [Polygon(b.outline) for b in pat.blocks if b.edge >= 0 or b.vertex >= 0]
        tab_blocks = [b for b in pat.blocks if b.edge < 0 and b.vertex < 0]
        plates = {e: Polygon(p) for e, p in pat.params["label_tabs"].items()}
        for e, plate in plates.items():
            # A line width clear of every beam and joint, its own beam included...
            assert min(plate.distance(o) for o in others) >= 0.99 * line, (pc.name, e)
            # ... held to its own half beam by a neck that touches both,
            own = [Polygon(b.outline) for b in pat.blocks if b.edge == int(e)]
            necks = [Polygon(b.outline) for b in tab_blocks if b.layers[0] == 0 and not Polygon(b.outline).equals(plate)
                     and Polygon(b.outline).distance(plate) < 1e-6 and min(Polygon(b.outline).distance(o) for o in own) < 1e-6]
            assert len(necks) == 1, (pc.name, e)
            # ... apart from every other tab,
            assert all(plate.distance(q) > line for f, q in plates.items() if f != e)
        # ... and its marks the coupons' dot size at least, each on the tab's top.
        for b in tab_blocks:
            if b.layers[0] == pat.params["label_layer"]:
                mark = Polygon(b.outline)
                ring = np.asarray(b.outline, float)
                sides = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
                assert sides.min() >= dot_size_mm(s4) - 1e-6 and mark.area >= dot_size_mm(s4) ** 2 - 1e-6
                assert any(p.buffer(1e-6).contains(mark) for p in plates.values())


def test_tally():
    assert tally(1) == ["dot"] and tally(5) == ["bar"] and tally(13) == ["bar", "bar", "dot", "dot", "dot"]


def test_tab_rows_keep_every_mark_and_the_row_length():
    from fourdmesh.pieces.labels import mark_geometry, tab_rows

    g = mark_geometry(load_profile("stacker_s4"))
    for label in range(1, 60):
        for row_mm in (g["bar"], 2 * g["bar"] + g["gap"], 12.0):
            rows = tab_rows(tally(label), row_mm, g)
            assert [m for r in rows for m in r] == tally(label)
            assert all(sum(g[m] for m in r) + g["gap"] * (len(r) - 1) <= row_mm + 1e-9 for r in rows)
    assert tab_rows(["bar"], g["bar"] - 0.1, g) == []


def test_each_piece_reports_its_fidelity(chair):
    """Each piece: its beams against its part of the surface, in mm and % of the whole's diagonal;
    the largest over the pieces is the whole's (QA saw a piece 2.08 % off under a whole of 1.998 %)."""
    from fourdmesh.pieces.outputs import format_totals, totals_report
    from fourdmesh.report import format_report

    whole = chair.fidelity
    fids = [pc.fidelity for pc in chair.pieces]
    assert max(f.max_mm for f in fids) == pytest.approx(whole.max_mm, rel=1e-12)
    totals = totals_report(chair)
    for pc, f, row in zip(chair.pieces, fids, totals["per_piece"]):
        assert 0 < f.max_mm <= whole.max_mm and f.diagonal_mm == whole.diagonal_mm
        rep = pc.result.report()
        assert rep["fidelity"]["max_mm"] == round(f.max_mm, 3) and rep["fidelity"]["bound_mm"] == chair.bound_mm
        assert rep["fidelity"]["max_pct_of_diagonal"] == round(100 * f.max_mm / whole.diagonal_mm, 3)
        text = format_report(rep)
        assert f"{pc.name} of {len(chair.pieces)}: measured on its part of the surface" in text
        shown = f"{rep['fidelity']['max_mm']:.2f} mm = {rep['fidelity']['max_pct_of_diagonal']:.2f} %"
        assert f"fidelity: Hausdorff distance to the beam mesh {shown} of the diagonal" in text or \
            f"fidelity: farthest surface point from a beam {shown} of the diagonal" in text
        assert row["fidelity"]["max_mm"] == rep["fidelity"]["max_mm"]
        assert f"{shown} from its part of the surface" in format_totals(totals)
    if chair.method == "shrinkage":
        # Independently (MeshLab's Hausdorff filter, not libigl): each piece's beam mesh is no farther
        # from the input surface than that piece reports.
        import pymeshlab

        seat = chair_seat()
        for pc, f in zip(chair.pieces, fids):
            ms = pymeshlab.MeshSet()
            ms.add_mesh(pymeshlab.Mesh(chair.vertices_3d, chair.faces[pc.faces].astype(np.int32)))
            ms.add_mesh(pymeshlab.Mesh(seat.vertices, seat.faces.astype(np.int32)))
            out = ms.get_hausdorff_distance(sampledmesh=0, targetmesh=1, samplevert=True, sampleedge=True,
                                            sampleface=True, samplenum=20000)
            # Both are sampled estimates (MeshLab also samples the edges): as QA found for one piece,
            # they agree within 0.08 % of the diagonal.
            assert out["max"] <= f.max_mm + 0.0008 * whole.diagonal_mm, (pc.name, out["max"], f.max_mm)


def test_pieces_are_flatter_than_the_whole(s4):
    """Each shrinkage piece has its own conformal map: its worst stretch is below the whole's."""
    seat = chair_seat(width_mm=300, depth_mm=250, rise_mm=40, dip_mm=30, n=12)
    opts = DesignOptions(beam_height_mm=THIN, edge_length_mm=40.0, **NO_SIM)
    whole = run_design(seat, opts, s4)
    split = design(seat, opts, s4, pieces=2)

    def worst(flat):
        return float(np.max(flat.flat_length_mm / flat.target_length_mm))

    assert max(worst(p.result.pattern.flat) for p in split.pieces) < worst(whole.pattern.flat)


def test_edge_pieces_gives_loose_edges_to_one_piece():
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    edges = np.array([[0, 1], [1, 2], [0, 2], [1, 3], [2, 3], [3, 4], [4, 5]])  # 3-4, 4-5 hang off
    own = edge_pieces(6, faces, np.array([0, 1]), edges, 2)
    assert own[1].all()  # 1-2 between the two faces: on the cut
    assert own.sum(axis=1).tolist() == [1, 2, 1, 1, 1, 1, 1]
    assert own[5, 1] and own[6, 1]


def test_outputs_and_cli(tmp_path, s4, capsys):
    out = tmp_path / "seat"
    surface = chair_seat(width_mm=300.0, depth_mm=200.0, n=8)
    mesh = tmp_path / "seat.stl"
    import trimesh

    trimesh.Trimesh(surface.vertices, surface.faces, process=False).export(mesh)
    (out).mkdir()
    (out / "pattern.gcode").write_text("stale\n")
    rc = main(["design", str(mesh), "--beam-height", str(THIN), "--max-piece", "250x220", "--edge-length", "60",
               "-o", str(out), "--json", "--no-simulate"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    rep = json.loads(captured.out)["report"]
    assert rep["pieces"] >= 2 and rep["feasibility"]["feasible"]
    pj = json.loads((out / "pieces.json").read_text())
    assert [p["folder"] for p in pj["pieces"]] == [f"piece-{i + 1}" for i in range(rep["pieces"])]
    for p in pj["pieces"]:
        for name in ("pattern.gcode", "pattern.json", "preview.svg", "report.txt", "report.json"):
            assert (out / p["folder"] / name).is_file()
        piece_rep = json.loads((out / p["folder"] / "report.json").read_text())
        assert piece_rep["simulation"] is None  # --no-simulate reaches every piece
        assert piece_rep["fidelity"]["max_mm"] <= rep["fidelity"]["max_mm"]
        flat = json.loads((out / p["folder"] / "pattern.json").read_text())
        from fourdmesh.pieces.split import fits_rectangle

        assert fits_rectangle(np.array(flat["vertices"]), 250.0, 220.0)  # --max-piece, at some turn
    for j in pj["joins"]:
        a, b = j["length_after_mm"]
        assert abs(a - b) / min(a, b) < 0.005
    assert not (out / "pattern.gcode").exists()  # the stale one-piece output is gone
    assert (out / "assembly.svg").read_text().startswith("<svg")
    assert "pieces" in (out / "report.txt").read_text()
    # A one-piece design into the same folder drops pieces.json (print would read it first).
    flat_mesh = tmp_path / "small.stl"
    small_plane = samples.plane(size_mm=80.0, n=3)
    trimesh.Trimesh(small_plane.vertices, small_plane.faces, process=False).export(flat_mesh)
    assert main(["design", str(flat_mesh), "--beam-height", str(THIN), "-o", str(out), "--no-simulate"]) == 0
    assert not (out / "pieces.json").exists() and (out / "pattern.gcode").exists()


@pytest.mark.parametrize("args, msg", [(["--pieces", "0"], "--pieces 0"), (["--max-piece", "3x"], "--max-piece"),
                                       (["--pieces", "99"], "--pieces 99")])
def test_bad_piece_options(tmp_path, args, msg, capsys):
    assert main(["design", "sample:plane", "-o", str(tmp_path / "o"), "--beam-height", str(THIN), *args]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_pack_on_beds_keeps_parts_apart_and_inside(s4):
    from fourdmesh.fabrication.placement import pack_on_beds

    rng = np.random.default_rng(7)
    x0, y0, x1, y1 = s4.printable_xy_mm
    for trial in range(20):
        sizes = [(rng.uniform(20, 300), rng.uniform(20, 200)) for _ in range(rng.integers(1, 9))]
        spots = pack_on_beds(sizes, s4, gap_mm=10.0)
        for i, (b, x, y) in enumerate(spots):
            w, h = sizes[i]
            assert x0 - 1e-9 <= x and x + w <= x1 + 1e-9 and y0 - 1e-9 <= y and y + h <= y1 + 1e-9
            for j in range(i):
                bj, xj, yj = spots[j]
                wj, hj = sizes[j]
                if bj == b:  # same bed: 10 mm apart on x or on y
                    assert x + w + 10 - 1e-9 <= xj or xj + wj + 10 - 1e-9 <= x or \
                        y + h + 10 - 1e-9 <= yj or yj + hj + 10 - 1e-9 <= y
        area = sum(w * h for w, h in sizes)
        assert max(b for b, _, _ in spots) + 1 >= area / ((x1 - x0) * (y1 - y0))


def _extrusions(lines):
    return sum(1 for line in lines if line.startswith("G1") and " E" in line and " X" in line)


def test_small_pieces_share_a_bed(tmp_path, s4):
    # 40 mm given: the search is skipped (it picks 30 mm, at twice the time), the beams are fewer.
    res = design(samples.saddle(n=10), DesignOptions(beam_height_mm=THIN, edge_length_mm=40.0), s4, pieces=2)
    assert len(res.beds) == 1 and res.beds[0].pieces == [0, 1]
    bed = res.beds[0].gcode
    assert list(scan_safety(bed, limits_from_profile(s4))) == []
    # The shared bed prints every extrusion of both pieces, once.
    assert _extrusions(bed) == sum(_extrusions(p.result.gcode) for p in res.pieces)
    written = write_pieces(res, tmp_path / "o")
    for pc in res.pieces:  # each piece says where its own shape lands after triggering
        assert (tmp_path / "o" / pc.name / "simulation.json").is_file()
        assert (tmp_path / "o" / pc.name / "predicted.obj").is_file()
        piece_rep = json.loads((tmp_path / "o" / pc.name / "report.json").read_text())
        assert piece_rep["simulation"]["deviation_mm"]["max"] >= 0
    pj = json.loads(written["pieces.json"].read_text())
    assert pj["beds"] == [{"name": "bed-1", "gcode": "bed-1.gcode", "pieces": ["piece-1", "piece-2"],
                           "extent_mm": pj["beds"][0]["extent_mm"]}]
    assert (tmp_path / "o" / "bed-1.gcode").read_text().splitlines() == bed


def test_a_refusal_in_pieces_keeps_what_one_piece_would_need(s4, monkeypatch):
    # When no length cuts the surface into feasible pieces, the one-piece verdict (the alpha or the
    # deviation one piece would need) is still the user's other way out: the line must keep it.
    import fourdmesh.pieces.design as pieces_mod

    monkeypatch.setattr(pieces_mod, "_shrinkage_try", lambda *a, **k: None)  # every length beyond the bound
    reason = "one piece is refused (material): the design would need a shrinkage ratio alpha <= 0.663"
    with pytest.raises(UserError) as err:
        pieces_mod.design_pieces(samples.spherical_cap(radius_mm=100.0, half_angle_rad=1.2, n=12),
                                 DesignOptions(beam_height_mm=THIN), s4, reason=reason)
    text = str(err.value)
    assert "cuts the surface into pieces" in text and "alpha <= 0.663" in text and "\n" not in text


def test_label_marks_follow_the_machines_modes():
    # Read with the one G-code machine: relative moves, inches and M83 land where the printer puts them.
    prog = ["G21", "G90", "M83", "G1 Z0.2 F600", "G1 X10 Y10", "G1 X20 Y10 E1", "G1 Z0.4", "G91",
            "G1 X5 E0.5", "G90", "G20", "G1 X1 Y1", "G1 X2 Y1 E0.1", "G21"]
    low = top_layer_marks(prog, 0.2)
    high = top_layer_marks(prog, 0.4)
    assert [m.tolist() for m in low] == [[[10.0, 10.0], [20.0, 10.0]]]
    assert sorted(m.tolist() for m in high) == [[[20.0, 10.0], [25.0, 10.0]], [[25.4, 25.4], [50.8, 25.4]]]


def test_the_length_search_goes_on_past_a_failing_length():
    """pieces.search: fewest pieces first, then the finest (or coarsest) feasible length within the
    bound; past a feasible length coarser ones are only cut into fewer pieces; shorter lengths
    when the first strays beyond the bound."""
    from fourdmesh.pieces.search import PREFER, Plan, search_lengths
    from fourdmesh.pieces.split import NoCut

    def run(outcomes, lengths, finer=(), mode="finest", cap=6):
        asked = []

        def plan_at(length, max_pieces):
            asked.append((length, max_pieces))
            got = outcomes[length]
            if got == "nocut":
                raise NoCut("no cut")
            if got == "beyond":
                return None
            n, bad = got
            if max_pieces is not None and n > max_pieces:
                raise NoCut("more pieces than allowed")
            return Plan(length, n, bad, 1.0, lambda: length)

        found = search_lengths(lengths, finer, plan_at, 5.0, mode=mode, max_pieces=cap)
        return (None if found.plan is None else found.plan.build()), asked, found.tried

    assert PREFER == "finest"  # as the one-piece density search
    # No cut at the first length; then 3 pieces, 2, 2 again, 2 with an infeasible edge, 1 (only at a
    # cap of 1), and beyond the bound.
    out = {10: "nocut", 11: (3, 0), 12: (2, 0), 13: (2, 0), 14: (2, 3), 15: (1, 0), 16: "beyond", 17: (1, 0)}
    lengths = [10, 11, 12, 13, 14, 16, 17]
    chosen, asked, tried = run(out, lengths)
    assert chosen == 12  # the finest of the fewest-piece feasible lengths
    assert asked == [(10, 6), (11, 6), (12, 2), (13, 1), (14, 1), (16, 1)]  # then only fewer pieces; never past the bound
    assert tried[0] == "10.0 mm -> no cut into at most 6 pieces" and "beyond" in tried[-1]
    chosen, asked, _ = run(out, [10, 11, 12, 13, 15, 16, 17])
    assert chosen == 15 and asked[-1] == (15, 1)  # one piece is as few as it gets: the search stops
    chosen, asked, _ = run(out, lengths, mode="coarsest")
    assert chosen == 13 and [c for _, c in asked] == [6, 6, 3, 2, 2, 2]
    # --pieces N and bending: the first feasible, as for one piece.
    chosen, asked, _ = run(out, [10, 11, 12, 13], mode="first", cap=None)
    assert chosen == 11 and [a for a, _ in asked] == [10, 11]
    # The first length strays: shorter ones, coarse to fine, until one is feasible within the bound.
    chosen, asked, _ = run({20: "beyond", 17: "beyond", 14: (2, 1), 12: (2, 0), 10: (2, 0)}, [20, 22], [17, 14, 12, 10])
    assert chosen == 12 and [a for a, _ in asked] == [20, 17, 14, 12]
    # Nothing feasible: the fewest infeasible edges, to be reported.
    chosen, _, _ = run({1: (2, 5), 2: (2, 1), 3: "beyond"}, [1, 2, 3])
    assert chosen == 2
    chosen, _, tried = run({1: "beyond"}, [1])
    assert chosen is None and len(tried) == 1
