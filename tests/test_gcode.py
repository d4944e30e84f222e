"""G-code from hand-built patterns, checked by reading the G-code back."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from test_toolpath import beam_blocks, make_pattern, rect

from fourdmesh.fabrication import emit, gcode, placement
from fourdmesh.errors import GcodeError, UserError
from fourdmesh.fabrication.estimate import estimate_lines
from fourdmesh.fabrication.safety import limits_from_profile, scan_safety
from fourdmesh.fabrication.tokens import parse_line
from fourdmesh.pattern.model import Block, BlockKind
from fourdmesh.profile import load_profile
from fourdmesh.fabrication.toolpath import plan_toolpaths


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def with_process(profile, **changes):
    return profile.model_copy(update={"process": profile.process.model_copy(update=changes)})


def program(pattern, profile, **kw):
    tp = placement.place_on_bed(plan_toolpaths(pattern, profile), profile)
    return gcode.build_gcode(tp, profile, title=kw.pop("title", "test"), **kw).lines


class Readback:
    """Follows a program as the firmware would: moves, extrusions, layers, types, feeds."""

    def __init__(self, lines):
        self.extrusions = []  # (layer, type, x0, y0, x1, y1, z, e, feed)
        self.travels = []  # (x0, y0, x1, y1, retracted)
        self.f_words = []
        self.layer_z = {}
        self.m73 = []
        pos = {"X": 0.0, "Y": 0.0, "Z": 0.0}
        absolute, rel_e = True, False
        layer, kind, feed, retracted = -1, None, None, False
        for line in lines:
            if line.startswith(";LAYER:"):
                layer = int(line[7:])
            elif line.startswith(";TYPE:"):
                kind = line[6:]
            cmd = parse_line(line)
            if cmd is None:
                continue
            p = cmd.params
            if cmd.code == "G90":
                absolute = True
            elif cmd.code == "M83":
                rel_e = True
            elif cmd.code == "M82":
                rel_e = False
            elif cmd.code == "M73":
                self.m73.append((p.get("P"), p.get("R")))
            elif cmd.code in ("G0", "G1"):
                assert absolute and (rel_e or "E" not in p or layer < 0)
                if "F" in p:
                    self.f_words.append(p["F"])
                    feed = p["F"]
                new = {a: p.get(a, pos[a]) for a in "XYZ"}
                e = p.get("E", 0.0)
                moved = (new["X"], new["Y"]) != (pos["X"], pos["Y"])
                if moved and e > 0:
                    self.extrusions.append((layer, kind, pos["X"], pos["Y"], new["X"], new["Y"], new["Z"], e, feed))
                    self.layer_z.setdefault(layer, set()).add(new["Z"])
                elif moved and layer >= 0:
                    self.travels.append((pos["X"], pos["Y"], new["X"], new["Y"], retracted))
                elif not moved and "E" in p and "Z" not in p:
                    retracted = e < 0
                pos = new

    def of(self, kind, min_mm=0.0):
        rows = [r for r in self.extrusions if r[1] == kind]
        seg = np.array([r[2:6] for r in rows]).reshape(-1, 2, 2)
        length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
        return seg[length >= min_mm]


@pytest.fixture(scope="module")
def beam_gcode(profile):
    return program(make_pattern(beam_blocks()), profile, meta={"method": "shrinkage", "alpha": 0.78})


@pytest.fixture(scope="module")
def beam_read(beam_gcode):
    return Readback(beam_gcode)


def test_raster_directions_read_back_from_the_gcode(beam_read):
    act = beam_read.of("actuator", min_mm=3)
    pas = beam_read.of("passive", min_mm=3)
    assert len(act) >= 20 * 7 and len(pas) >= 20 * 7
    d_act, d_pas = act[:, 1] - act[:, 0], pas[:, 1] - pas[:, 0]
    assert np.abs(d_act[:, 1]).max() < 2e-3  # along the beam axis (x)
    assert np.abs(d_pas[:, 0]).max() < 2e-3  # across it


def test_extrusion_per_mm_matches_the_bead_cross_section(beam_read, profile):
    w, h, d = profile.process.line_width_mm, 0.2, profile.filament_diameter_mm
    expected = ((w - h) * h + math.pi * (h / 2) ** 2) / (math.pi * d * d / 4)
    rows = np.array([(math.hypot(r[4] - r[2], r[5] - r[3]), r[7]) for r in beam_read.extrusions])
    long = rows[rows[:, 0] > 1.0]
    np.testing.assert_allclose(long[:, 1] / long[:, 0], expected, rtol=2e-3)
    assert emit.extrusion_per_mm(profile, h, w) == pytest.approx(expected, rel=1e-12)


def test_extrusion_multiplier_scales_e(profile):
    prof = with_process(profile, extrusion_multiplier=1.1)
    assert emit.extrusion_per_mm(prof, 0.2, 0.9) == pytest.approx(1.1 * emit.extrusion_per_mm(profile, 0.2, 0.9))


def test_layers_and_z_values(beam_gcode, beam_read):
    layers = [int(l[7:]) for l in beam_gcode if l.startswith(";LAYER:")]
    assert layers == list(range(20))
    for k, zs in beam_read.layer_z.items():
        assert zs == {round((k + 1) * 0.2, 3)}
    z_comments = [float(l[3:]) for l in beam_gcode if l.startswith(";Z:")]
    np.testing.assert_allclose(z_comments, 0.2 * np.arange(1, 21), atol=1e-9)
    assert sum(l == ";LAYER_CHANGE" for l in beam_gcode) == 20
    assert all(l == ";HEIGHT:0.2" for l in beam_gcode if l.startswith(";HEIGHT:"))


def test_part_is_centred_inside_the_bed_margin(beam_read, profile, beam_gcode):
    xs = np.array([[r[2], r[4]] for r in beam_read.extrusions]).ravel()
    ys = np.array([[r[3], r[5]] for r in beam_read.extrusions]).ravel()
    px0, py0, px1, py1 = profile.printable_xy_mm
    half = profile.process.line_width_mm / 2
    assert xs.min() - half >= px0 and xs.max() + half <= px1
    assert ys.min() - half >= py0 and ys.max() + half <= py1
    assert (xs.min() + xs.max()) / 2 == pytest.approx((px0 + px1) / 2, abs=2e-3)
    assert (ys.min() + ys.max()) / 2 == pytest.approx((py0 + py1) / 2, abs=2e-3)
    assert list(scan_safety(beam_gcode, limits_from_profile(profile))) == []


def test_header_fields(beam_gcode, profile):
    head = beam_gcode[:40]
    text = "\n".join(head)
    time_s = int(re.search(r"^;TIME:(\d+)$", text, re.M).group(1))
    est = estimate_lines(beam_gcode, profile)
    assert time_s == round(est.time_s)
    assert re.search(r"^; estimated printing time \(normal mode\) = (\d+h )?(\d+m )?\d+s$", text, re.M)
    metres = float(re.search(r"^;Filament used: ([\d.]+)m$", text, re.M).group(1))
    e_sum = sum(c.params.get("E", 0.0) for c in map(parse_line, beam_gcode) if c and c.code in ("G0", "G1"))
    assert metres == pytest.approx(e_sum / 1000, abs=1e-4)
    grams = float(re.search(r"^; filament used \[g\] = ([\d.]+)$", text, re.M).group(1))
    area = math.pi * profile.filament_diameter_mm ** 2 / 4
    assert grams == pytest.approx(e_sum * area / 1000 * profile.material.density_g_cm3, abs=0.01)
    size = re.search(r"^; size: L ([\d.]+) x W ([\d.]+) x H ([\d.]+) mm$", text, re.M)
    assert [float(v) for v in size.groups()] == [pytest.approx(60.0, abs=0.01), pytest.approx(7.3, abs=0.01), 4.0]
    assert ";LAYER_COUNT:20" in head and ";FLAVOR:Marlin" in head
    assert "; method: shrinkage" in head and "; alpha: 0.78" in head
    # The header comes before the start template, whose lines follow verbatim.
    start = profile.render("start")
    i = beam_gcode.index(start[0])
    assert beam_gcode[i:i + len(start)] == start
    assert beam_gcode[-len(profile.render("end")):] == profile.render("end")


def test_m73_progress_at_every_layer(beam_gcode):
    m73 = [parse_line(l) for l in beam_gcode if l.startswith("M73")]
    percent = [c.params["P"] for c in m73]
    remaining = [c.params["R"] for c in m73]
    assert len(m73) == 20 + 2  # start, each layer, end
    assert percent == sorted(percent) and percent[0] == 0 and percent[-1] == 100
    assert remaining == sorted(remaining, reverse=True) and remaining[-1] == 0
    # Each layer's M73 sits right after its ;LAYER: comment.
    for i, line in enumerate(beam_gcode):
        if line.startswith(";LAYER:"):
            assert beam_gcode[i + 1].startswith("M73 P")


def test_every_line_parses_and_only_known_commands_appear(beam_gcode):
    codes = set()
    for line in beam_gcode:
        cmd = parse_line(line)
        if cmd is not None:
            assert cmd.code, line
            codes.add(cmd.code)
            assert all(math.isfinite(v) for v in cmd.params.values()), line
    assert {"G0", "G1", "G90", "M83", "M73"} <= codes
    assert codes <= {"G0", "G1", "G28", "G90", "G91", "G92", "M73", "M82", "M83", "M84", "M104", "M106",
                     "M107", "M109", "M140", "M190"}


def test_only_changes_are_written(beam_gcode):
    feed = None
    body = beam_gcode[beam_gcode.index(";LAYER_CHANGE"):beam_gcode.index("M73 P100 R0")]
    for line in body:
        cmd = parse_line(line)
        if cmd and cmd.code in ("G0", "G1") and "F" in cmd.params:
            assert cmd.params["F"] != feed, f"repeated feed: {line}"
            feed = cmd.params["F"]
    # Horizontal raster lines leave Y out; vertical ones leave X out.
    assert any(re.fullmatch(r"G1 X[\d.]+ E[\d.]+", l) for l in beam_gcode)
    assert any(re.fullmatch(r"G1 Y[\d.]+ E[\d.]+", l) for l in beam_gcode)


def test_first_layer_feed(beam_read, profile):
    first = {r[8] for r in beam_read.extrusions if r[0] == 0}
    rest = {r[8] for r in beam_read.extrusions if r[0] > 0}
    assert first == {profile.process.first_layer_feed_mm_min}
    assert rest == {profile.process.print_feed_mm_min}


def two_beams():
    far = beam_blocks(origin=(0.0, 60.0), edge=1)
    return make_pattern(beam_blocks() + far)


def test_long_travels_retract_and_short_ones_do_not(profile):
    read = Readback(program(two_beams(), profile))
    limit = profile.process.retract_min_travel_mm
    long = [t for t in read.travels if math.hypot(t[2] - t[0], t[3] - t[1]) > limit]
    short = [t for t in read.travels if math.hypot(t[2] - t[0], t[3] - t[1]) <= limit]
    assert long and short
    assert all(t[4] for t in long) and not any(t[4] for t in short)


def test_z_hop_lifts_on_retracted_travels(profile):
    prof = with_process(profile, z_hop_mm=0.4)
    lines = program(two_beams(), prof)
    hops = [i for i, l in enumerate(lines) if l.startswith("G0") and parse_line(lines[i - 1]).code == "G1"
            and "Z" in parse_line(lines[i - 1]).params]
    assert hops
    for i in hops:
        z_up = parse_line(lines[i - 1]).params["Z"]
        z_down = parse_line(lines[i + 1]).params["Z"]
        assert z_up == pytest.approx(z_down + 0.4)
        assert parse_line(lines[i - 2]).params.get("E", 0) < 0  # retracted before the hop


def test_too_big_pattern_is_refused_with_both_sizes(profile):
    big = make_pattern(beam_blocks(ends=(0.0, 100.0, 500.0, 600.0)))
    with pytest.raises(UserError) as err:
        placement.place_on_bed(plan_toolpaths(big, profile), profile)
    msg = str(err.value)
    assert "600.0 x 7.3 mm" in msg and "500 x 300 mm" in msg and "into pieces" in msg
    assert "\n" not in msg


def test_unplaced_toolpaths_are_refused(profile):
    tp = plan_toolpaths(make_pattern(beam_blocks(origin=(-100.0, 0.0))), profile)
    with pytest.raises(UserError, match="place_on_bed"):
        gcode.build_gcode(tp, profile, title="x")


def test_unsafe_profile_template_never_reaches_a_file(profile, tmp_path):
    bad = profile.model_copy(update={"gcode": profile.gcode.model_copy(update={"end": "G1 X9999 F3000\n"})})
    out = tmp_path / "p.gcode"
    out.write_text("old\n")
    tp = placement.place_on_bed(plan_toolpaths(make_pattern(beam_blocks()), bad), bad)
    with pytest.raises(GcodeError, match="leaves the build volume"):
        gcode.write_gcode(out, tp, bad, title="x")
    assert out.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["p.gcode"]


def test_write_gcode_returns_the_summary(profile, tmp_path, beam_gcode):
    tp = placement.place_on_bed(plan_toolpaths(make_pattern(beam_blocks()), profile), profile)
    out = tmp_path / "sub" / "pattern.gcode"
    summary = gcode.write_gcode(out, tp, profile, title="test", meta={"method": "shrinkage", "alpha": 0.78})
    assert out.read_text().splitlines() == beam_gcode
    est = estimate_lines(beam_gcode, profile)
    assert summary.time_s == pytest.approx(est.time_s)
    assert summary.filament_mm == pytest.approx(est.filament_mm)
    assert summary.size_mm == pytest.approx((60.0, 7.3, 4.0), abs=0.01)
    assert summary.layers == 20 and summary.lines == len(beam_gcode)
    assert summary.weight_g == pytest.approx(gcode.weight_g(profile, est.filament_mm))
    assert summary.as_dict()["size_mm"] == [60.0, 7.3, 4.0]


def test_joint_and_porous_blocks_print_at_half_density(profile):
    w = profile.process.line_width_mm
    square = np.array([[0, 0], [20, 0], [20, 20], [0, 20]], dtype=float)
    pat = make_pattern([Block(BlockKind.JOINT, square, (0, 2), 0.0, 0.5, -1, 0),
                        Block(BlockKind.POROUS, rect(20, 60), (0, 2), math.pi / 2, 0.5, 0)], n_layers=2)
    read = Readback(program(pat, profile))
    joint = [r for r in read.extrusions if r[1] == "joint" and r[0] == 0 and abs(r[4] - r[2]) > 5]
    ys = np.unique(np.round([r[3] for r in joint], 3))
    assert np.diff(ys).mean() == pytest.approx(2 * w, rel=0.1)
    turned = [r for r in read.extrusions if r[1] == "joint" and r[0] == 1 and abs(r[5] - r[3]) > 5]
    assert turned and all(abs(r[4] - r[2]) < 1e-6 for r in turned)  # layer 1 runs the other way
    assert any(r[1] == "porous" for r in read.extrusions)


def test_build_gcode_estimate_indexes_the_final_lines(profile):
    tp = placement.place_on_bed(plan_toolpaths(make_pattern(beam_blocks()), profile), profile)
    prog = gcode.build_gcode(tp, profile, title="t")
    again = estimate_lines(prog.lines, profile)
    assert prog.estimate.time_s == pytest.approx(again.time_s, rel=1e-12)
    assert prog.estimate.lines == len(prog.lines)
    layer_at = {i for i, l in enumerate(prog.lines) if l.startswith(";LAYER")}
    ours = {i: t for i, t in prog.estimate.checkpoints if i in layer_at}
    theirs = {i: t for i, t in again.checkpoints if i in layer_at}
    assert len(ours) == 40 and ours.keys() == theirs.keys()
    for i in ours:
        assert ours[i] == pytest.approx(theirs[i], rel=1e-9, abs=1e-9)


def test_too_tall_and_empty_patterns_are_refused(profile):
    short_printer = profile.model_copy(update={"build_volume": profile.build_volume.model_copy(update={"z_mm": 3.0})})
    tp = plan_toolpaths(make_pattern(beam_blocks()), short_printer)
    with pytest.raises(UserError, match="4.00 mm high .* reaches only 3 mm"):
        placement.place_on_bed(tp, short_printer)
    with pytest.raises(UserError, match="nothing to print"):
        placement.place_on_bed(plan_toolpaths(make_pattern([]), profile), profile)


def test_constraint_layers_on_top_or_bottom_read_back(profile):
    """A convex bend (constraint on top) and a concave one (at the bottom) in one print."""
    def bending_beam(origin, act_layers, con_layers, edge):
        ends = beam_blocks(origin=origin, edge=edge)
        act = rect(10, 50, origin=origin)
        return [ends[0], ends[2], Block(BlockKind.ACTUATOR, act, act_layers, 0.0, 1.0, edge),
                Block(BlockKind.CONSTRAINT, act, con_layers, math.pi / 2, 1.0, edge)]

    blocks = bending_beam((0.0, 0.0), (0, 12), (12, 20), 0) + bending_beam((0.0, 20.0), (8, 20), (0, 8), 1)
    read = Readback(program(make_pattern(blocks), profile))
    ys = np.array([(r[3] + r[5]) / 2 for r in read.extrusions])
    mid_y = (ys.min() + ys.max()) / 2
    for layer, kind, x0, y0, x1, y1, *_ in read.extrusions:
        if kind not in ("actuator", "constraint") or math.hypot(x1 - x0, y1 - y0) < 3:
            continue
        convex = (y0 + y1) / 2 < mid_y  # the beam at y = 0 sits lower on the bed
        expect = ("actuator" if layer < 12 else "constraint") if convex else ("constraint" if layer < 8 else "actuator")
        assert kind == expect, (layer, kind, convex)
        assert (abs(y1 - y0) < 1e-6) == (kind == "actuator")  # actuator along x, constraint across


def test_the_body_is_a_pure_function_of_the_toolpaths(profile):
    """emit_body: the same toolpaths give the same lines and numbers, and nothing else in
    the program (header, templates, M73) comes from it."""
    from fourdmesh.fabrication.emit import emit_body

    tp = placement.place_on_bed(plan_toolpaths(make_pattern(beam_blocks()), profile), profile)
    first, again = emit_body(tp, profile), emit_body(tp, profile)
    assert first.lines == again.lines and first.layer_lines == again.layer_lines
    for a, b in zip(first.moves, again.moves):
        np.testing.assert_array_equal(a, b)
    assert not any(l.startswith(("M73", "; fourdmesh", "M104", "M109")) for l in first.lines)
    program = gcode.build_gcode(tp, profile, title="t")
    body_in_program = [l for l in program.lines if not l.startswith("M73")]
    n = len(first.lines)
    start = body_in_program.index(first.lines[0])
    assert body_in_program[start:start + n] == first.lines
