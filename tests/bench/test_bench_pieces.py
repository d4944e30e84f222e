"""Benchmark: designs in pieces with the searches on, and a designed design printed in pieces.

Run: python -m pytest -m bench -s tests/bench/test_bench_pieces.py

1. The 420 x 400 mm chair seat on the Stacker S4, both methods, as ``fourdmesh design`` runs
   it (the one-piece design refused as too large, then the split): pieces, cut, joins and
   their mismatch, labels printed, fidelity of the pieces together against the bound, time as
   a ratio to a one-piece design of one half of the seat measured in the same run.
2. A cap too curved for one piece (R 100 mm, 1.2 rad): refused as one piece by the density
   search, feasible in pieces.
3. A design in pieces printed on a simulated printer with --yes: every line of every bed
   once, in order.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from test_pieces import chair_seat  # noqa: E402

from fourdmesh.mesh import samples  # noqa: E402
from fourdmesh.design import DesignOptions, run_design  # noqa: E402
from fourdmesh.pieces.design import bookkeeping, design  # noqa: E402
from fourdmesh.profile import load_profile  # noqa: E402

pytestmark = pytest.mark.bench


def _labels_read(res, s4) -> tuple[int, int, int]:
    """(labels printed, of which on tabs, read back right from the G-code)."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    from fourdmesh.pieces.labels import read_label, top_layer_marks

    printed = tabs = right = 0
    for pc in res.pieces:
        pat = pc.result.pattern
        if "label_layer" not in pat.params:
            continue
        marks = top_layer_marks(pc.result.gcode, (pat.params["label_layer"] + 1) * pat.layer_height_mm)
        offset = np.array(pc.result.stage_info["placement"]["offset_mm"])
        on_tabs = pat.params.get("label_tabs", {})
        tabs += len(on_tabs)
        for e, label in pc.labels.items():
            printed += pc.label_fits[e]
            p0, p1 = pat.flat.vertices[pat.flat.edges[e]] + offset
            # On its tab, or on its own half beam (a neighbour's marks near a joint are not its).
            region = (np.asarray(on_tabs[str(e)]) + offset if str(e) in on_tabs else
                      unary_union([Polygon(np.asarray(b.outline) + offset) for b in pat.blocks
                                   if b.edge == e and b.layers[0] == 0]))
            got = read_label(marks, p0, p1, s4, pat.beam_width_mm / 2, region=region)
            right += got == (label if pc.label_fits[e] else 0)
    return printed, tabs, right


def _figures(name, res, seconds):
    s4 = res.profile
    printed, tabs, right = _labels_read(res, s4)
    labels = sum(len(p.labels) for p in res.pieces)
    book = bookkeeping(res)
    print(f"\n{name}: {res.partition.n_pieces} pieces ({res.reason}); beam {res.length_mm:.1f} mm; "
          f"cut {res.partition.cut_length_mm:.0f} mm, {len(res.joins)} joins, max mismatch "
          f"{100 * res.max_mismatch:.5f} %; labels printed {printed}/{labels} ({tabs} on tabs), read back right "
          f"{right}/{labels}; fidelity {res.fidelity.max_mm:.2f} mm = {res.fidelity.max_pct:.3f} % "
          f"<= bound {res.bound_mm:.2f} mm; edges {book['edges']} = {book['whole']} whole + {book['halves']} halves; "
          f"infeasible {sum(int((~p.result.pattern.feasible).sum()) for p in res.pieces)}; {seconds:.1f} s")
    print("   lengths searched: " + ("; ".join(res.tried) if res.tried else "one, given"))
    for p in res.pieces:
        x0, y0, x1, y1 = p.result.stage_info["placement"]["bed_extent_mm"]
        f = p.result.pattern.flat
        print(f"   {p.name}: {x1 - x0:.0f} x {y1 - y0:.0f} mm on the bed, {len(f.edges)} beams, worst l0/l1 "
              f"{float(np.max(f.flat_length_mm / f.target_length_mm)):.3f}, {len(p.result.gcode)} G-code lines; "
              f"fidelity {p.fidelity.max_mm:.2f} mm = {p.fidelity.max_pct:.3f} % (mean {p.fidelity.mean_mm:.2f} mm)")
    assert max(p.fidelity.max_mm for p in res.pieces) == res.fidelity.max_mm
    assert right == labels


@pytest.mark.parametrize("method", ["shrinkage", "bending"])
def test_bench_chair_in_pieces(method):
    s4 = load_profile("stacker_s4")
    height = 0.8
    t0 = time.perf_counter()
    res = design(chair_seat(), DesignOptions(method=method, beam_height_mm=height), s4)
    t_pieces = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_design(chair_seat(width_mm=210.0, n=8), DesignOptions(method=method, beam_height_mm=height, allow_infeasible=True),
               s4)
    t_half = time.perf_counter() - t0
    _figures(f"chair 420 x 400 ({method})", res, t_pieces)
    print(f"   time ratio: in pieces / one half designed alone = {t_pieces / t_half:.2f}")
    assert res.partition.n_pieces >= 2 and res.feasible and res.max_mismatch < 0.005
    assert res.fidelity.max_mm <= res.bound_mm


@pytest.mark.parametrize("bound", [None, "0.7%"])
def test_bench_cap_too_curved_for_one_piece(bound):
    """Refused as one piece by the density search, feasible in pieces; with a 0.7 % bound the
    first length (25 mm) strays beyond it and the search goes on to shorter beams."""
    s4 = load_profile("stacker_s4")
    cap = samples.spherical_cap(radius_mm=100.0, half_angle_rad=1.2, n=12)
    t0 = time.perf_counter()
    res = design(cap, DesignOptions(beam_height_mm=0.8, max_deviation=bound), s4)
    _figures(f"cap R 100 mm, 1.2 rad, bound {bound or 'default'}", res, time.perf_counter() - t0)
    assert hasattr(res, "pieces") and res.feasible and "refused" in res.reason


def test_bench_fine_bending_net_in_pieces():
    """The labels of a bending net as fine as the chair's (14.6 mm), none of which fits on its beam."""
    s4 = load_profile("stacker_s4")
    seat = chair_seat(width_mm=200.0, depth_mm=150.0, rise_mm=7.0, dip_mm=3.0, n=10)
    t0 = time.perf_counter()
    res = design(seat, DesignOptions(method="bending", beam_height_mm=0.8, net_spacing_mm=14.6), s4, pieces=2)
    _figures("seat 200 x 150 (bending, 14.6 mm net, --pieces 2)", res, time.perf_counter() - t0)
    assert res.feasible


def test_bench_print_designed_pieces(fake_printer_factory, tmp_path):
    from fourdmesh.cli import main
    from fourdmesh.fabrication.tokens import strip_comment
    from fourdmesh.pieces.outputs import write_pieces

    s4 = load_profile("stacker_s4")
    res = design(samples.saddle(n=10), DesignOptions(beam_height_mm=0.4, edge_length_mm=30.0), s4, max_piece="100x100")
    out = tmp_path / "o"
    write_pieces(res, out)
    printer = fake_printer_factory()
    t0 = time.perf_counter()
    assert main(["print", str(out), "--port", printer.port, "--yes"]) == 0
    seconds = time.perf_counter() - t0
    ran = [e["cmd"] for e in printer.log() if e["cmd"].startswith("G1 ")]
    want = []
    import json

    for bed in json.loads((out / "pieces.json").read_text())["beds"]:
        want += [c for c in (strip_comment(line) for line in (out / bed["gcode"]).read_text().splitlines())
                 if c.startswith("G1 ")]
    print(f"\nprinted {len(res.beds)} beds of {res.partition.n_pieces} pieces: {len(ran)} moves in {seconds:.1f} s")
    assert ran == want


def _sweep_cases():
    return [
        ("saddle, bending, 3 pieces", lambda: samples.saddle(n=12), {"method": "bending"}, 3),
        ("cylinder patch, bending, 2 pieces", lambda: samples.cylinder_patch(n=12), {"method": "bending"}, 2),
        ("dome, shrinkage, 3 pieces", lambda: samples.dome(n=10), {"beam_height_mm": 0.4}, 3),
        ("cap, shrinkage 20 mm, 2 pieces", lambda: samples.spherical_cap(n=10),
         {"beam_height_mm": 0.4, "edge_length_mm": 20.0}, 2),
        ("lampshade, shrinkage, 3 pieces", samples.lampshade, {"beam_height_mm": 0.4}, 3),
        ("seat 260 x 200, bending 18 mm, 4 pieces",
         lambda: chair_seat(width_mm=260, depth_mm=200, rise_mm=10, dip_mm=5, n=10),
         {"method": "bending", "net_spacing_mm": 18.0}, 4),
    ]


@pytest.mark.parametrize("case", range(len(_sweep_cases())))
def test_bench_labels_on_varied_inputs(case):
    """Every join label printed (on its half beam or a tab), read back right from the G-code; every
    tab a line width clear of every beam and joint; the G-code inside the bed."""
    from shapely.geometry import Polygon

    from fourdmesh.fabrication.safety import limits_from_profile, scan_safety

    name, make, kw, n = _sweep_cases()[case]
    s4 = load_profile("stacker_s4")
    kw = {"beam_height_mm": 0.8, **kw}
    t0 = time.perf_counter()
    res = design(make(), DesignOptions(simulate=False, **kw), s4, pieces=n)
    seconds = time.perf_counter() - t0
    printed, tabs, right = _labels_read(res, s4)
    labels = sum(len(p.labels) for p in res.pieces)
    line = s4.process.line_width_mm
    clear = min((min(Polygon(p).distance(Polygon(b.outline)) for b in pc.result.pattern.blocks
                     if b.edge >= 0 or b.vertex >= 0)
                 for pc in res.pieces for p in pc.result.pattern.params.get("label_tabs", {}).values()),
                default=float("inf"))
    print(f"\n{name}: labels printed {printed}/{labels} ({tabs} on tabs), read back right {right}/{labels}; "
          f"nearest tab to a beam or joint {clear:.2f} mm (line {line} mm); whole {res.fidelity.max_mm:.2f} mm, pieces "
          f"{', '.join(f'{p.fidelity.max_mm:.2f}' for p in res.pieces)} mm; {seconds:.1f} s")
    assert printed == right == labels and clear >= 0.99 * line
    assert max(p.fidelity.max_mm for p in res.pieces) == res.fidelity.max_mm
    for pc in res.pieces:
        assert list(scan_safety(pc.result.gcode, limits_from_profile(s4))) == []
