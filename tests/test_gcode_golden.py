"""The fast G-code stage against programs written by the plain one (tests/data_gcode).

The golden files were written by gcode.py before its G-code/estimate stage was made fast
(numbers estimated and checked from arrays instead of re-read text): the program it writes
now must be the same, byte for byte, and its estimate the same as reading the text back.
"""

from __future__ import annotations

import gzip
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from fourdmesh import __version__
from fourdmesh.fabrication import emit, gcode, placement
from fourdmesh.fabrication.tokens import fmt_num
from fourdmesh.fabrication.estimate import EstimateStream, estimate_lines
from fourdmesh.errors import GcodeError, UserError
from fourdmesh.fabrication.safety import limits_from_profile, scan_safety
from fourdmesh.pattern.model import BlockKind, Layer, ToolPath, Toolpaths

DATA = Path(__file__).parent / "data_gcode"
_spec = importlib.util.spec_from_file_location("make_golden", DATA / "make_golden.py")
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)


def golden_lines(name: str) -> list[str]:
    with gzip.open(DATA / f"{name}.gcode.gz", "rt", encoding="utf-8") as fh:
        lines = fh.read().splitlines()
    # The first line names the version that wrote it.
    lines[0] = lines[0].replace(lines[0].split()[2].rstrip(":"), __version__, 1)
    return lines


CASES = [(name, prof, changes) for name, prof, changes, _, _ in golden.CASES]


@pytest.fixture(scope="module", params=CASES, ids=[c[0] for c in CASES])
def case(request):
    name, prof, changes = request.param
    profile = golden.case_profile(prof, changes)
    placed = placement.place_on_bed(golden.load_toolpaths(DATA / f"{name}.npz"), profile)
    return name, profile, placed, gcode.build_gcode(placed, profile, title=name, meta=golden.META)


def test_program_is_byte_identical_to_the_golden_file(case):
    name, _, _, program = case
    expected = golden_lines(name)
    assert len(program.lines) == len(expected)
    diff = [(i, a, b) for i, (a, b) in enumerate(zip(program.lines, expected)) if a != b]
    assert not diff, diff[:5]


def test_estimate_equals_reading_the_text_back(case):
    _, profile, _, program = case
    text = estimate_lines(program.lines, profile)
    ours = program.estimate
    assert ours.time_s == text.time_s  # the same floating-point steps: bit for bit
    assert ours.filament_mm == text.filament_mm and ours.moves == text.moves
    assert (ours.travel_mm, ours.extrude_mm, ours.heat_up_s) == (text.travel_mm, text.extrude_mm, text.heat_up_s)
    assert ours.layers == text.layers and ours.lines == text.lines == len(program.lines)
    # Checkpoints index the final lines (after the M73s were put in): same times at the layers.
    layer_at = {i for i, l in enumerate(program.lines) if l.startswith((";LAYER_CHANGE", ";LAYER:"))}
    mine = {i: t for i, t in ours.checkpoints if i in layer_at}
    theirs = {i: t for i, t in text.checkpoints if i in layer_at}
    assert mine == theirs and len(mine) == len(layer_at)


def test_text_scan_of_the_written_file_finds_nothing(case, tmp_path):
    name, profile, placed, program = case
    out = tmp_path / f"{name}.gcode"
    gcode.write_gcode(out, placed, profile, title=name, meta=golden.META)
    with open(out, encoding="utf-8") as fh:
        assert list(scan_safety(fh, limits_from_profile(profile))) == []


def test_a_body_move_outside_the_volume_is_refused_with_its_line(case):
    """The array check must catch what the text scan catches, and name the line."""
    name, profile, placed, _ = case
    off_x = profile.build_volume.x_mm + 5.0
    layer = placed.layers[3]
    detour = ToolPath(np.array([[10.0, 10.0], [off_x, 10.0]]), BlockKind.PASSIVE, 0.9, extrude=False)
    broken = Toolpaths(placed.layers[:3] + [Layer(layer.index, layer.z_mm, layer.height_mm,
                                                  [layer.paths[0], detour, *layer.paths[1:]])] + placed.layers[4:])
    with pytest.raises(GcodeError, match=rf"line \d+: move to X{off_x:g} leaves the build volume"):
        gcode.build_gcode(broken, profile, title=name)


def test_numeric_moves_equal_their_text_on_a_window_boundary(case):
    """Runs of moves shorter and longer than the planner window, mixed with text lines."""
    _, profile, _, program = case
    lines = program.lines
    first = next(i for i, l in enumerate(lines) if l.startswith(("G0 ", "G1 ")) and i > 40 and "E" in l)
    for run in (3, 17, 40, 700):
        stream = EstimateStream(profile)
        stream.lines(lines[:first])
        block = lines[first:first + run]
        words = [dict((w[0], float(w[1:])) for w in l.split()[1:]) if l[:1] == "G" else None for l in block]
        idx = [i for i, w in enumerate(words) if w is not None]
        cols = [np.array([words[i].get(c, np.nan) for i in idx]) for c in "XYZEF"]
        assert all(l.startswith(("G0 ", "G1 ", ";", "M73 ")) for l in block)  # M73: no motion
        stream.moves(run, idx, *cols,
                     layer_change=[i for i, l in enumerate(block) if l.startswith(";LAYER_CHANGE")],
                     layer_colon=[i for i, l in enumerate(block) if l.startswith(";LAYER:")])
        stream.lines(lines[first + run:])
        ours, text = stream.finish(), estimate_lines(lines, profile)
        assert (ours.time_s, ours.filament_mm, ours.checkpoints) == (text.time_s, text.filament_mm, text.checkpoints)


def test_part_extent_and_placement_match_a_walk_over_every_path(case):
    """Measured once per distinct path, as if over every layer's every path."""
    name, profile, placed, _ = case
    local = golden.load_toolpaths(DATA / f"{name}.npz")
    rows = [(p.points, p.width_mm, l.z_mm) for l in local.layers for p in l.paths if p.extrude and len(p.points)]
    pts = np.vstack([r[0] for r in rows])
    half = max(r[1] for r in rows) / 2
    expect = (pts[:, 0].min() - half, pts[:, 1].min() - half, pts[:, 0].max() + half, pts[:, 1].max() + half,
              max(r[2] for r in rows))
    assert placement.part_extent(local) == expect
    shift = placed.layers[0].paths[0].points[0] - local.layers[0].paths[0].points[0]
    for a, b in zip(local.layers, placed.layers):
        assert (a.index, a.z_mm, a.height_mm, len(a.paths)) == (b.index, b.z_mm, b.height_mm, len(b.paths))
        for p, q in zip(a.paths, b.paths):
            np.testing.assert_array_equal(q.points, p.points + shift)
            assert (q.kind, q.width_mm, q.extrude) == (p.kind, p.width_mm, p.extrude)
    # Shared before, shared after: one moved object per distinct path.
    ids = lambda tp: len({id(p) for l in tp.layers for p in l.paths})  # noqa: E731
    assert ids(placed) == ids(local)
    x0, y0, x1, y1, _ = placement.part_extent(placed)
    px0, py0, px1, py1 = profile.printable_xy_mm
    assert (x0 + x1) / 2 == pytest.approx((px0 + px1) / 2) and (y0 + y1) / 2 == pytest.approx((py0 + py1) / 2)


def test_non_finite_toolpath_is_refused_in_one_line(case):
    name, profile, placed, _ = case
    bad = ToolPath(np.array([[10.0, 10.0], [np.nan, 12.0]]), BlockKind.PASSIVE, 0.9)
    layer = placed.layers[0]
    broken = Toolpaths([Layer(layer.index, layer.z_mm, layer.height_mm, [bad, *layer.paths])] + placed.layers[1:])
    with pytest.raises(UserError, match="not a finite number") as err:
        gcode.build_gcode(broken, profile, title=name)
    assert "\n" not in str(err.value)


def test_a_start_template_in_inches_gets_g21_before_the_body(case):
    """G20 left on by the start template: the body's numbers are mm, so G21 comes first (the
    pre-send scan, which reads G20, would refuse the program without it -- 25.4x too large)."""
    name, profile, placed, golden_program = case
    inch = profile.model_copy(update={"gcode": profile.gcode.model_copy(
        update={"start": "G28\nG20\n", "end": "M84\n"})})
    program = gcode.build_gcode(placed, inch, title=name)
    at = program.lines.index("G20")
    assert program.lines[at + 1:at + 4] == ["G90", "M83", "G21"]
    assert program.estimate.time_s == estimate_lines(program.lines, inch).time_s
    assert list(scan_safety(program.lines, limits_from_profile(inch))) == []
    without = [line for line in program.lines if line != "G21"]
    assert next(iter(scan_safety(without, limits_from_profile(inch))), None) is not None


def test_column_number_words_equal_num():
    rng = np.random.default_rng(0)
    special = [0.0, -0.0, -0.0004, 0.0004, 1e-9, -1e-9, 100.0, 0.1, -0.1, 5e-6, 519.9995]
    for digits in (3, 5):
        values = np.round(np.concatenate([rng.uniform(-500, 500, 5000), special]), digits)
        assert list(emit.number_words(values, {}, digits)) == [fmt_num(v, digits) for v in values.tolist()]
