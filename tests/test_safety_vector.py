"""The pre-send scan, which follows a chunk's moves and modal commands as arrays, against a
reference that reads one line at a time (parse_line, Machine.apply / Machine.move): the same
violations -- lines, texts, messages, order -- on random programs."""

from __future__ import annotations

import math
import random
import re

import numpy as np
import pytest

from fourdmesh.fabrication import safety
from fourdmesh.fabrication.machine import MOVE_CODES, Machine
from fourdmesh.fabrication.safety import SafetyLimits, arc_box, quoted, scan_safety
from fourdmesh.fabrication.tokens import parse_line, strip_line_number

LIMITS = SafetyLimits(x_mm=220, y_mm=200, z_mm=250, hotend_max_c=275, bed_max_c=110)
MODES = ("G90", "G91", "M82", "M83", "G20", "G21", "G92", "G28")


def _reference(lines, limits):
    """(line number, text, problem) of every violation, a line at a time."""
    machine = Machine(known=False)
    bounds = {"X": limits.x_mm, "Y": limits.y_mm, "Z": limits.z_mm}
    tol = limits.tolerance_mm
    out = []
    for no, line in enumerate(lines, 1):
        cmd = parse_line(line)
        if cmd is None:
            continue
        if cmd.text[:1] in ("N", "n"):  # a host log's numbered line: its command
            numbered = parse_line(strip_line_number(cmd.text))
            if numbered is None:
                continue
            cmd = numbered
        code, p = cmd.code, cmd.params
        problem = None
        if code in safety._TEMPERATURES:
            problem = safety._temperature_violation(cmd, limits) or safety._unfollowed(cmd)
        elif code in MOVE_CODES or not code:
            problem = _move(machine, code, p, bounds, tol)
        elif code in MODES:
            machine.apply(code, p)
        else:
            problem = safety._unfollowed(cmd)
        if problem:
            out.append((no, quoted(cmd.text), problem))
    return out


def _move(machine, code, p, bounds, tol):
    for axis in "XYZ":
        value = p.get(axis)
        if value is not None and not math.isfinite(value):
            return f"{axis} has no valid number"
    x0, y0 = machine.pos["X"], machine.pos["Y"]
    known = machine.known["X"] and machine.known["Y"]
    machine.move(p)
    for axis in "XYZ":
        at = machine.machine_mm(axis)
        if axis in p and at is not None and (at < -tol or at > bounds[axis] + tol):
            return f"move to {axis}{at - machine.offset[axis]:g} leaves the build volume (0..{bounds[axis]:g} mm)"
    if code in ("G2", "G3") and known:
        turns = p.get("P", 0.0)
        box = arc_box(np.array([x0]), np.array([y0]), np.array([machine.pos["X"]]), np.array([machine.pos["Y"]]),
                      np.array([[p.get(w, math.nan) * machine.scale for w in "IJR"]]), np.array([code == "G2"]),
                      np.array([turns if math.isfinite(turns) else 0.0]))
        for n, (axis, low) in enumerate((("X", True), ("X", False), ("Y", True), ("Y", False))):
            at = float(box[n][0]) + machine.offset[axis]
            if (at < -tol) if low else (at > bounds[axis] + tol):
                return (f"arc reaches {axis}{at - machine.offset[axis]:.6g} between its end points and leaves "
                        f"the build volume (0..{bounds[axis]:g} mm)")
    return None


_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def assert_same(got, want):
    """The same violations; a position in a message may differ in its last printed digit, as
    sums of relative moves in arrays differ from one-by-one sums in the last bits
    (Machine.program), which the 6 digits of a message can show."""
    assert [(n, t, _NUMBER.sub("#", p)) for n, t, p in got] == [(n, t, _NUMBER.sub("#", p)) for n, t, p in want]
    for (_, _, a), (_, _, b) in zip(got, want):
        for x, y in zip(_NUMBER.findall(a), _NUMBER.findall(b)):
            assert math.isclose(float(x), float(y), rel_tol=1e-5, abs_tol=1e-9), (a, b)


def _coord(rng, bound):
    r = rng.random()
    if r < 0.15:  # just inside or outside an edge
        edge = rng.choice([0.0, bound])
        return edge + rng.choice([-0.5, -0.01, 0.0, 0.01, 0.5])
    return round(rng.uniform(-15, bound + 15), 2)


def _program(rng, n):
    out = [] if rng.random() < 0.4 else ["G28", "G90"]
    for _ in range(n):
        r = rng.random()
        x, y, z = _coord(rng, 220), _coord(rng, 200), round(rng.uniform(-1, 255), 1)
        if r < 0.35:
            out.append(f"G1 X{x} Y{y}" + (f" Z{z}" if rng.random() < 0.15 else "")
                       + (f" E{rng.uniform(0, 3):.3f}" if rng.random() < 0.5 else ""))
        elif r < 0.45:  # relative steps
            out.append(f"G1 X{rng.uniform(-30, 30):.2f} Y{rng.uniform(-30, 30):.2f}")
        elif r < 0.55:
            centre = rng.choice([f"I{rng.uniform(-60, 60):.2f} J{rng.uniform(-60, 60):.2f}",
                                 f"R{rng.choice([-1, 1]) * rng.uniform(5, 120):.2f}", "I0 J0", "R0"])
            out.append(f"{rng.choice(['G2', 'G3'])} X{x} Y{y} {centre}" + (" P1" if rng.random() < 0.1 else ""))
        else:
            out.append(rng.choice([
                "G91", "G90", "G91", "G90", "M82", "M83", "G20", "G21", "G21", "G92 X-30", "G92 X0 Y0", "G92 Z5",
                f"G92 X{x} Y{y} E0", "G92 E0", "G92 X", "G28 X", "G28 Y", "G28", "G28 Z", f"X{x} Y{y}", f"x{x} y{y}",
                f"g1 x{x}", f"N{rng.randrange(100)} G1 X{x} Y{y}*{rng.randrange(256)}", f"N7 M104 S{rng.choice([200, 300])}*3",
                f"G1 X{x} Y{y} ; a comment", f"G1 X{x} (inline) Y{y}", "; only a comment", "", "M400", "G1 E5 F3000",
                "G1 X", "G1 Y Z3", "G1 X1 S0", f"G1X{x}Y{y}", "M104 S999", "M140 S120", "M109 R280", "M190 S60",
                "M104 S", "G10 S300", "M303 E-1 S130", "M106 S255", "M106 X1", "G5 X1", "G55", "G18", "G92.1",
                "M117 X999 hello", "G1 Y" + "9" * 400, "M118 Z5", "M104 S200 B300", "M104 S200 B", "M109 R", "M140 R150", "M190 S", "M104 X5 S100",
                "M140 S60 Z1", "M109 S250 B260", "M568 P0 R300", "M303 E0 S300", "T1", "M84 X", "G29", "G4 P100", "I5", f"G0 F9000 Z{z}",
            ]))
    return out


@pytest.mark.parametrize("seed", range(8))
def test_the_array_scan_finds_what_a_line_at_a_time_reference_finds(seed):
    rng = random.Random(seed)
    lines = _program(rng, 3000)
    want = _reference(lines, LIMITS)
    got = [(v.line_no, v.text, v.problem) for v in scan_safety(lines, LIMITS, max_violations=math.inf)]
    assert_same(got, want)
    kinds = {p.split()[0] for _, _, p in want}
    assert {"move", "arc", "hotend", "bed"} <= kinds and len(want) > 100


def test_chunks_and_the_violation_limit_as_the_reference(monkeypatch):
    """Across chunks (the machine carries on) and stopping at max_violations, in line order."""
    from fourdmesh.fabrication import tokens

    monkeypatch.setattr(tokens, "CHUNK_LINES", 97)
    lines = _program(random.Random(11), 2000)
    want = _reference(lines, LIMITS)
    got = [(v.line_no, v.text, v.problem) for v in scan_safety(lines, LIMITS, max_violations=math.inf)]
    assert_same(got, want)
    first = [(v.line_no, v.text, v.problem) for v in scan_safety(lines, LIMITS, max_violations=7)]
    assert_same(first, want[:7])


def test_a_file_read_as_bytes_scans_as_its_lines(tmp_path):
    lines = _program(random.Random(5), 2000)
    path = tmp_path / "p.gcode"
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())
    with open(path, "rb") as fh:
        got = [(v.line_no, v.text, v.problem) for v in scan_safety(fh, LIMITS, max_violations=math.inf)]
    assert_same(got, _reference(lines, LIMITS))


def test_the_warnings_count_every_violation_and_quote_the_first_of_each_kind():
    """safety_warnings counts the moves out of the volume without a message each: its counts
    and first lines are scan_safety's."""
    from fourdmesh.fabrication.safety import Violation, safety_warnings
    from fourdmesh.profile import load_profile

    profile = load_profile("stacker_s4")
    limits = safety.limits_from_profile(profile)
    lines = _program(random.Random(3), 3000)
    lines = [ln.replace("220", "520") for ln in lines]
    every = list(scan_safety(lines, limits, max_violations=math.inf))
    kinds: dict[str, list[Violation]] = {}
    for v in every:
        kinds.setdefault(v.kind, []).append(v)
    warnings = safety_warnings(lines, profile)
    assert len(warnings) == len(kinds) >= 4
    for (kind, found), line in zip(sorted(kinds.items(), key=lambda kv: list(safety._KIND_WORDS).index(kv[0])), warnings):
        assert line.startswith(f"{len(found)} ") and f"the first at {found[0]};" in line


@pytest.mark.parametrize("seed", range(3))
def test_the_estimate_verb_reads_once_what_estimate_and_scan_read_apart(tmp_path, seed):
    """``fourdmesh estimate`` tokenises the file once for the estimator and the scan: the same
    estimate (every figure and checkpoint) and the same warnings as estimate_file and
    safety_warnings apart -- and the same refusal of a move without a number."""
    from fourdmesh.cli import main
    from fourdmesh.cli.estimate import estimate_and_warnings
    from fourdmesh.errors import GcodeError
    from fourdmesh.fabrication.estimate import estimate_file
    from fourdmesh.fabrication.safety import safety_warnings
    from fourdmesh.profile import load_profile

    profile = load_profile("stacker_s4")
    lines = [ln for ln in _program(random.Random(20 + seed), 4000) if ln not in ("G1 X", "G1 Y Z3", "G1 Y" + "9" * 400)]
    lines += [";LAYER_CHANGE", "M109 S215", "G4 P200", "M204 S800", "M201 X500", "G1 X10 Y10 F3000"] * 3
    path = tmp_path / "p.gcode"
    path.write_text("\n".join(lines) + "\n")
    est, warnings = estimate_and_warnings(path, profile)
    assert est == estimate_file(path, profile) and est.moves > 1000
    assert warnings == safety_warnings(lines, profile) and len(warnings) >= 4
    assert main(["estimate", str(path)]) == 0
    bad = tmp_path / "bad.gcode"
    bad.write_text("\n".join(lines[:500] + ["G1 X"] + lines[500:]) + "\n")
    with pytest.raises(GcodeError) as apart:
        estimate_file(bad, profile)
    with pytest.raises(GcodeError) as together:
        estimate_and_warnings(bad, profile)
    assert str(together.value) == str(apart.value) and "line 501" in str(apart.value)


def _verb_program(rng, n):
    """_program without the moves the estimator refuses, with bare lines that move the scan's
    nozzle and not the estimator's ("I5 X300": the estimator follows a bare line only when it
    starts with a move word and all its numbers are there), M201 cuts and layer comments."""
    out = [ln for ln in _program(rng, n) if ln not in ("G1 X", "G1 Y Z3", "G1 Y" + "9" * 400)]
    for _ in range(n // 40):
        x, y = _coord(rng, 220), _coord(rng, 200)
        out.insert(rng.randrange(len(out)), rng.choice([
            f"I5 X{x}", f"J2 Y{y} X{x}", f"X{x} E", "M201 X500", "M201 X800", ";LAYER_CHANGE",
            "G1 X10 Y10 F3000", "M204 S800", "G4 P20", "G91", f"G1 X{rng.uniform(-9, 9):.2f}", "G90"]))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_the_verb_scan_on_the_estimators_run_warns_as_the_scan_alone(tmp_path, monkeypatch, seed):
    """The verb's scan takes its positions from the estimator's machine run where it would follow
    the same moves from the same state, and runs its own machine where not: over many chunks
    (the state carried on, lost to a bare line the estimator skips, found again), the same
    warnings as the scan alone and the same estimate as estimate_file; and a file of plain
    moves and modes never needs the scan's own run."""
    from fourdmesh.cli.estimate import estimate_and_warnings
    from fourdmesh.fabrication import tokens
    from fourdmesh.fabrication.estimate import estimate_file
    from fourdmesh.fabrication.safety import safety_warnings, scan_safety
    from fourdmesh.profile import load_profile

    own = []
    real = safety._own_run
    monkeypatch.setattr(safety, "_own_run", lambda *a: own.append(1) or real(*a))
    monkeypatch.setattr(tokens, "CHUNK_BYTES", 1500 + 500 * seed)
    profile = load_profile("stacker_s4")
    lines = _verb_program(random.Random(40 + seed), 3000)
    path = tmp_path / "p.gcode"
    path.write_text("\n".join(lines) + "\n")
    est, warnings = estimate_and_warnings(path, profile)
    chunks = len(own)
    assert est == estimate_file(path, profile)
    alone = safety_warnings(lines, profile)
    assert warnings == alone and len(warnings) >= 4
    # Every violation of the scan alone, against the line-at-a-time reference, on these lines too.
    got = [(v.line_no, v.text, v.problem) for v in scan_safety(lines, safety.limits_from_profile(profile),
                                                                max_violations=math.inf)]
    assert_same(got, _reference(lines, safety.limits_from_profile(profile)))
    with open(path, "rb") as fh:
        n_chunks = sum(1 for _ in tokens.read_program(fh))
    assert 0 < chunks < n_chunks  # some chunks on the estimator's run, some on the scan's own
    del own[:]
    plain = [ln for ln in lines if ln[:2] in ("G0", "G1", "G9", "G2", "G3", "M1") or ln.startswith(("G28", "M8"))]
    path.write_text("\n".join(plain) + "\n")
    est, warnings = estimate_and_warnings(path, profile)
    assert not own  # the estimator's run every time
    assert warnings == safety_warnings(plain, profile) and len(warnings) >= 2


def test_the_verb_scan_follows_its_own_nozzle_once_it_has_left_the_estimators(tmp_path, monkeypatch):
    """A bare "I5 X510" moves the scan's nozzle (the estimator skips the line): the relative move
    two chunks later leaves the volume for the scan alone, and so for the verb."""
    from fourdmesh.cli.estimate import estimate_and_warnings
    from fourdmesh.fabrication import tokens
    from fourdmesh.fabrication.safety import safety_warnings
    from fourdmesh.profile import load_profile

    monkeypatch.setattr(tokens, "CHUNK_BYTES", 1000)
    profile = load_profile("stacker_s4")
    pad = ["; " + "padding " * 10] * 20  # a chunk and more of comments
    lines = ["G28", "G90", "G1 X100 Y100", "I5 X510", *pad, "G1 Y50", *pad, "G91", "G1 X20", "G90", "G1 X10 Y10"]
    path = tmp_path / "p.gcode"
    path.write_text("\n".join(lines) + "\n")
    alone = safety_warnings(lines, profile)
    assert len(alone) == 1 and f"line {lines.index('G1 X20') + 1}: move to X530" in alone[0]
    assert estimate_and_warnings(path, profile)[1] == alone
