"""The one G-code machine: modal state read alike by the scan, the estimator and the journal.

Each case is a program and where the nozzle must be after it (logical mm, and machine mm for
the scan); the three consumers must agree with the case and so with each other.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_estimate_events import moves_one_by_one, program_inputs

from fourdmesh.fabrication.estimate import estimate_lines
from fourdmesh.fabrication.safety import SafetyLimits, check_gcode_file, scan_safety
from fourdmesh.fabrication.machine import Machine
from fourdmesh.fabrication.tokens import COLUMNS, parse_line, read_program
from fourdmesh.printer.journal import ModalState
from fourdmesh.profile import load_profile

LIMITS = SafetyLimits(x_mm=220, y_mm=220, z_mm=250, hotend_max_c=275, bed_max_c=110)


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def problems(lines) -> list[str]:
    return [f"{v.line_no}:{v.problem}" for v in scan_safety(lines, LIMITS)]


def follow(lines) -> Machine:
    m = Machine()
    for line in lines:
        cmd = parse_line(line)
        if cmd is None:
            continue
        if cmd.code in ("G0", "G1", "G2", "G3"):
            m.move(cmd.params)
        else:
            m.apply(cmd.code, cmd.params)
    return m


# program, logical (x, y, z, e) after it, travel + extrude path (mm) from the start at 0
CASES = {
    "G20 then G21": (["G28", "G20", "G1 X1 Y2 Z0.5 F60", "G21", "G1 X10"], (10.0, 50.8, 12.7, 0.0),
                     math.sqrt(25.4 ** 2 + 50.8 ** 2 + 12.7 ** 2) + 15.4),
    "G91 and back": (["G28", "G1 X10 Y10", "G91", "G1 X5 Y-2", "G1 X5", "G90", "G1 X30"], (30.0, 8.0, 0.0, 0.0),
                     math.hypot(10, 10) + math.hypot(5, 2) + 5 + 10),
    "M83 then M82": (["G28", "M83", "G1 X10 E1 F3000", "G1 X20 E1", "M82", "G1 X30 E5"], (30.0, 0.0, 0.0, 5.0), 30.0),
    "G92 on E and X": (["G28", "G1 X100 E3", "G92 X0 E0", "G1 X50 E2"], (50.0, 0.0, 0.0, 2.0), 150.0),
    "G28 one axis": (["G28", "G1 X100 Y120 Z10", "G28 X", "G1 Y130"], (0.0, 130.0, 10.0, 0.0),
                     math.sqrt(100 ** 2 + 120 ** 2 + 10 ** 2) + 10),  # homing is not planned motion
    "G91 moves E too": (["G28", "G1 X10 E1", "G91", "G1 X1 E0.5", "G90", "G1 X20 E2"], (20.0, 0.0, 0.0, 2.0), 20.0),
}


@pytest.mark.parametrize("name", CASES)
def test_machine_estimator_and_journal_agree_on_the_position(profile, name):
    lines, (x, y, z, e), path_mm = CASES[name]
    m = follow(lines)
    assert [m.pos[a] for a in "XYZE"] == pytest.approx([x, y, z, e], abs=1e-9)
    modal = ModalState()
    for line in lines:
        modal.apply(line)
    assert (modal.x_mm, modal.y_mm, modal.z_mm, modal.e_mm) == pytest.approx((x, y, z, e), abs=1e-9)
    assert (modal.absolute_xyz, modal.absolute_e, modal.inches) == (m.absolute, m.absolute_e, m.inches)
    est = estimate_lines(lines, profile)
    assert est.travel_mm + est.extrude_mm == pytest.approx(path_mm, rel=1e-12)
    assert problems(lines) == []


def test_g20_move_is_refused_exactly_as_its_millimetre_twin():
    """30 in = 762 mm: outside a 220 mm bed, whether written in inches or in mm."""
    inches = problems(["G28", "G20", "G1 X30"])
    mm = problems(["G28", "G21", "G1 X762"])
    assert inches == mm == ["3:move to X762 leaves the build volume (0..220 mm)"]
    assert problems(["G28", "G20", "G1 X8", "G21", "G1 X219"]) == []  # 203.2 mm, then mm again
    assert problems(["G28", "G20", "G91"] + ["G1 Z3"] * 4) == ["7:move to Z304.8 leaves the build volume (0..250 mm)"]


def test_g20_job_file_is_refused_before_it_is_sent(profile, tmp_path):
    from fourdmesh.errors import GcodeError

    path = tmp_path / "inches.gcode"
    path.write_text("G28\nG20\nG90\nG1 X30 Y2 F600\n")
    with pytest.raises(GcodeError, match=r"line 4: move to X762 leaves the build volume"):
        check_gcode_file(path, profile)


def test_scan_follows_g92_e_axes_and_partial_homing():
    assert problems(["G28", "G1 X100", "G92 X0", "G1 X120"]) == []  # machine 220
    assert problems(["G28", "G1 X100", "G92 X0", "G1 X130"]) == ["4:move to X130 leaves the build volume (0..220 mm)"]
    # G28 X homes X alone: X is known, Y still is not (a relative Y move is not guessed).
    assert problems(["G28 X", "G91", "G1 Y-5", "G1 X-1"]) == ["4:move to X-1 leaves the build volume (0..220 mm)"]
    assert problems(["M83", "G28", "G1 X10 E-5", "G92 E0", "G1 E-3"]) == []  # E is never a volume axis


def test_estimator_reads_g20_feed_and_extrusion_in_inches(profile):
    mm = estimate_lines(["G21", "M83", "G1 X25.4 E2.54 F1524"], profile)
    inch = estimate_lines(["G20", "M83", "G1 X1 E0.1 F60"], profile)  # 1524 mm/min
    assert inch.filament_mm == pytest.approx(mm.filament_mm) and inch.travel_mm + inch.extrude_mm == pytest.approx(25.4)
    assert inch.time_s == pytest.approx(mm.time_s, rel=1e-12)


def test_journal_resume_state_after_inches_relative_and_offsets():
    modal = ModalState()
    for line in ["G28", "G20", "G90", "G1 X1 Y1 F60", "M83", "G1 X2 E0.1", "G91", "G1 Z0.5", "G92 E0"]:
        modal.apply(line)
    assert modal.inches and not modal.absolute_xyz and not modal.absolute_e
    assert (modal.x_mm, modal.y_mm, modal.z_mm, modal.e_mm) == pytest.approx((50.8, 25.4, 12.7, 0.0))
    assert modal.feed_mm_min == pytest.approx(60 * 25.4)
    again = ModalState.from_dict(modal.to_dict())  # what a journal on disk gives back
    again.apply("G1 X1")
    assert again.x_mm == pytest.approx(76.2) and again.inches


def test_chunk_tokeniser_reads_what_parse_line_reads():
    rng = np.random.default_rng(5)
    lines = ["G1 X1.5 Y-2 E.25 F5000 ; c", "g1 x1", "G1 X1 X2", "G0 F9000 X10 Y10 Z.2", "G1 X1e3", "G1 X-0 Y+1",
             "G2 X1 Y2 I-.5 J.5 E.1", "", "  ;LAYER:3", "G1 X1 ;LAYER_CHANGE", "M104 S200", "G28 X", "N10 G1 X1*33",
             "G1 X12.", "G1 X.", "G1 X-", "G01 X3", "G1.5 X3", "G1 X1234567890123456", "G1 X123456789012345",
             "G1 (c) X1", "G1 X1 Y2\r", "T0", "G4 P100", "X10 Y5", "G1X5", "G1 X5;c", "\tG1\tY4", "G3 R5 X1",
             "M204 P800 T1500 ; accel", "M106 S255", "G92 E0", "M117 Hello X99", "M104 S-5", "G29", "T1",
             "M862.3 P \"MK3\"", "M73 P50 R10", "M220 S105.5", "G28 X Y", "M204 P800 P900", "G4 S1.5", "G1 X1 S0",
             "M107", "G90", "M83", "G21", "M140 S60.0"]
    for v in rng.uniform(-600, 600, 400):
        digits = int(rng.integers(0, 6))
        lines.append(f"G1 X{v:.{digits}f} E{rng.uniform(-2, 2):.5f} F{rng.integers(1, 20000)}")
    (chunk,) = read_program(lines)
    for i, line in enumerate(lines):
        cmd = parse_line(line)
        if chunk.code[i] >= 0:
            assert cmd.code == f"G{chunk.code[i]}", line
            words = {c: v for c, v in zip(COLUMNS, chunk.words[i].tolist()) if not math.isnan(v)}
            assert words == cmd.params, line
            assert all(math.copysign(1, words[k]) == math.copysign(1, cmd.params[k]) for k in words), line
        elif chunk.code[i] == -1:
            assert cmd is not None and (i, cmd) in chunk.commands
        else:
            assert cmd is None, line
    assert chunk.layer_colon.tolist() == [8] and chunk.layer_change.tolist() == [9]


@settings(max_examples=400, deadline=None)
@given(st.text(alphabet="GMTXYZEFSPN0123456789.-+eE ;()\tgx_*", max_size=24))
def test_parse_line_fast_path_reads_what_the_grammar_reads(line):
    """parse_line's split-based path (plain upper-case lines) against its regular grammar."""
    from fourdmesh.fabrication import tokens

    fast = tokens._parse_plain(line) if ";" not in line and "(" not in line else None
    if fast is None:
        return
    text = tokens.strip_comment(line)
    code = tokens._CODE.match(text)
    assert code and fast.text == text
    slow = tokens._params(text[code.end():])
    assert fast.params.keys() == slow.keys()
    assert all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in zip(fast.params.values(), slow.values()))


def test_scan_reports_moves_and_temperatures_in_line_order():
    assert problems(["G28", "M104 S999", "G1 X500", "M73 P1", "G92 E0", "G1 X10", "M140 S999"]) == [
        "2:hotend temperature 999 C is above the profile's limit 275 C",
        "3:move to X500 leaves the build volume (0..220 mm)",
        "7:bed temperature 999 C is above the profile's limit 110 C"]
    assert [v.line_no for v in scan_safety(["G28"] + ["G1 X300"] * 5, LIMITS, max_violations=2)] == [2, 3]


@pytest.mark.parametrize("seed", range(3))
def test_program_with_g92_e_resets_in_absolute_e_follows_move_and_apply(seed):
    """A slicer's absolute E reset by G92 E0 every layer (the run's shortcut for E): the same
    positions and deltas as following the commands one by one."""
    import random

    rng = random.Random(seed)
    steps = [("G20", {})] if seed == 2 else []
    for _ in range(300):
        if rng.random() < 0.1:
            steps.append(("G92", rng.choice([{"E": 0.0}, {"E": round(rng.uniform(-2, 2), 3)}, {"X": 5.0}])))
        else:
            steps.append(("G1", {a: round(rng.uniform(0, 50), 4) for a in rng.sample("XYEF", rng.randint(0, 3))}))
    one, many = Machine(), Machine()
    run = many.program(*program_inputs(steps))
    for k, delta in moves_one_by_one(one, steps):
        assert run.delta["E"][k] == delta[3] and run.after["E"][k] == one.pos["E"]
        assert run.after["X"][k] == pytest.approx(one.pos["X"], abs=1e-9)
    assert many.pos == pytest.approx(one.pos) and many.offset == pytest.approx(one.offset)


@pytest.mark.parametrize("seed", range(4))
def test_program_detail_gives_each_moves_offset_start_and_knowness_as_move_by_move(seed):
    """Machine.program(detail=True): per move the G92 offset in force (machine = logical +
    offset), the logical position and whether the axis was known before it -- as Machine.move
    and Machine.apply give them one command at a time, from an unknown start."""
    import random

    rng = random.Random(seed)
    modal = ["G90", "G91", "G20", "G21", "G92 X5", "G92 X-3 Y2 Z1", "G92 E0", "G28 X", "G28", "G28 Y Z", "M83"]
    program = [parse_line("G1 X1"), parse_line("G1 X2")]  # Y not known yet
    for _ in range(400):
        if rng.random() < 0.3:
            program.append(parse_line(rng.choice(modal)))
        else:
            program.append(parse_line(f"G1 X{rng.uniform(-9, 9):.2f}" + (f" Y{rng.uniform(0, 9):.2f}" if rng.random() < 0.7 else "")
                                      + (" Z1.5" if rng.random() < 0.2 else "")))
    one, words, events = Machine(known=False), [], []
    want = {k: {a: [] for a in "XYZ"} for k in ("offset", "before", "known_before", "after")}
    for cmd in program:
        if cmd.code == "G1":
            for a in "XYZ":
                want["offset"][a].append(one.offset[a])
                want["before"][a].append(one.pos[a])
                want["known_before"][a].append(one.known[a])
            one.move(cmd.params)
            for a in "XYZ":
                want["after"][a].append(one.pos[a])
            words.append([cmd.params.get(c, math.nan) for c in COLUMNS])
        else:
            one.apply(cmd.code, cmd.params)
            events.append((len(words), cmd.code, cmd.params))
    for axes in ("XYZE", "XYZ"):
        many = Machine(known=False)
        run = many.program(np.array(words), events, detail=True, axes=axes)
        for a in "XYZ":
            np.testing.assert_allclose(run.offset[a], want["offset"][a], atol=1e-9)
            np.testing.assert_allclose(run.before[a], want["before"][a], atol=1e-9)
            np.testing.assert_allclose(run.after[a], want["after"][a], atol=1e-9)
            assert run.known_before[a].tolist() == want["known_before"][a]
            assert many.offset[a] == pytest.approx(one.offset[a], abs=1e-9) and many.known[a] == one.known[a]
    assert len(set(want["offset"]["X"])) > 3 and not all(want["known_before"]["Y"])
