"""The pre-send scan reads G-code as Marlin does: its numbers (no exponent), the codes it cannot
follow, arcs by their real extent, every heater target, bare CR line ends, short quotes.

The word grammar is checked against the other end of every test, fake_printer (which reads
words as Marlin's parser does), on random lines; arcs against Marlin's own way of drawing them."""

from __future__ import annotations

import gzip
import json
import math
import random
import re
from pathlib import Path

import numpy as np
import pytest

from fake_printer import commands as fake_commands
from fake_printer.lines import _command_text, checksum
from fourdmesh.cli import main
from fourdmesh.errors import GcodeError
from fourdmesh.fabrication.machine import Machine
from fourdmesh.fabrication.tokens import COLUMNS
from fourdmesh.fabrication.safety import SafetyLimits, arc_box, check_gcode_file, limits_from_profile, scan_safety
from fourdmesh.fabrication.tokens import parse_line, read_program, strip_line_number
from fourdmesh.printer.journal import _plain_move_words, clean_command

LIMITS = SafetyLimits(x_mm=220, y_mm=220, z_mm=250, hotend_max_c=275, bed_max_c=110)


def violations(text: str, limits: SafetyLimits = LIMITS) -> list[tuple[int, str, str]]:
    return [(v.line_no, v.kind, v.problem) for v in scan_safety(text.split("\n"), limits, max_violations=math.inf)]


# -- the words: the host and fake_printer on random lines --------------------------------------


def _random_number(rng: random.Random) -> str:
    sign = rng.choice(["", "", "-", "+"])
    digits = str(rng.randint(0, 99999))
    body = rng.choice([digits, f"{digits}.{rng.randint(0, 999)}", f".{rng.randint(0, 999)}", f"{digits}.", digits])
    if rng.random() < 0.3:  # an exponent, as C would write it: Marlin reads a new E word there
        body += rng.choice(["e", "E"]) + rng.choice(["", "-", "+"]) + str(rng.randint(0, 5))
    if rng.random() < 0.05:
        body = rng.choice(["", "-", ".", "1.2.3", "5-3", "--4"])
    return sign + body


def random_line(rng: random.Random) -> str:
    code = rng.choice(["G0", "G1", "G1", "G2", "G3", "G92", "G28", "M104", "M109", "M140", "M303", "G10",
                       "g1", "m104", "G01", "G 1", "M 140"])
    parts = [code]
    for _ in range(rng.randint(0, 5)):
        letter = rng.choice("XYZEFIJRSPxyzefs")
        parts.append(rng.choice([" ", " ", " ", "", "  "]) + letter + rng.choice(["", "", " "]) + _random_number(rng))
    line = "".join(parts)
    if rng.random() < 0.15:
        at = rng.randint(len(code), len(line))
        line = line[:at] + " (Y9000 S999) " + line[at:]
    if rng.random() < 0.2:
        line = f"N{rng.randint(0, 9999)} {line}"
    if rng.random() < 0.2:
        line += f"*{rng.randint(0, 255)}"
    if rng.random() < 0.3:
        line += rng.choice([" ; X9000 M104 S999", ";E5", "  ;"])
    return line


def host_words(line: str):
    """What the scan reads: the command of a line (a host log's "N5 ..." too), as (code, words)."""
    cmd = parse_line(line)
    if cmd is not None and not cmd.code and cmd.text[:1] in ("N", "n"):
        numbered = parse_line(strip_line_number(cmd.text))
        if numbered is not None:
            cmd = numbered
    return None if cmd is None else (cmd.code, cmd.params)


def fake_printer_words(line: str):
    """What fake_printer reads of the line the job sends for it (numbered, with a checksum)."""
    sent = clean_command(line)
    if not sent:
        return None
    framed = f"N7 {sent}"
    text = _command_text(f"{framed}*{checksum(framed.encode())}".encode())
    if text[:3] in ("G1 ", "G0 "):
        plain = fake_commands._plain_words(text[3:])
        if plain is not None:
            return "G" + text[1], plain
    m = fake_commands._CODE_RE.match(text)
    if not m or m.group(1).upper() not in "GM":
        return None
    return f"{m.group(1).upper()}{int(m.group(2))}", fake_commands.parse_words(text[m.end():])


def _same_words(host: dict, fake: dict) -> bool:
    # A word without a number: NaN here, 0 on the printer (Marlin's value_float of nothing).
    return host.keys() == fake.keys() and all((math.isnan(v) and fake[k] == 0.0) or v == fake[k]
                                              for k, v in host.items())


def _chunk_words(lines: list[str]):
    """The chunked numpy reader's words of each line, as (code, words) or None."""
    out = []
    for chunk in read_program(lines):
        commands = dict(chunk.commands)
        for i in range(chunk.n_lines):
            if chunk.code[i] >= 0:
                out.append((f"G{int(chunk.code[i])}",
                            {c: float(v) for c, v in zip(COLUMNS, chunk.words[i]) if not math.isnan(v)}))
            elif i in commands:
                out.append((commands[i].code, commands[i].params))
            else:
                out.append(None)
    return out


def _equal(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return a[0] == b[0] and a[1].keys() == b[1].keys() and all(
        (math.isnan(v) and math.isnan(b[1][k])) or v == b[1][k] for k, v in a[1].items())


@pytest.mark.parametrize("seed", range(4))
def test_host_and_fake_printer_read_the_same_words_on_random_lines(seed):
    rng = random.Random(seed)
    lines = [random_line(rng) for _ in range(1500)]
    exponents = 0
    for line in lines:
        host, fake = host_words(line), fake_printer_words(line)
        if fake is None:  # nothing sent, or not a G/M command the printer runs: the scan sees no code
            assert host is None or not host[0], line
            continue
        assert host is not None and host[0] == fake[0], line
        assert _same_words(host[1], fake[1]), (line, host, fake)
        exponents += bool(re.search(r"\d[eE]", clean_command(line)))
        sent = clean_command(line)
        journal = _plain_move_words(sent)
        if journal is not None:  # the job's fast path: what parse_line reads
            assert journal == parse_line(sent).params, sent
    assert exponents > 100  # the case that mattered came up often
    # The chunked reader (numpy on plain moves, parse_line for the rest) reads each line as parse_line.
    raw = [parse_line(line) for line in lines]
    for line, got, want in zip(lines, _chunk_words(lines), raw):
        assert _equal(got, None if want is None else (want.code, want.params)), line


def test_chunked_reader_agrees_on_plain_random_moves():
    """Lines the numpy path takes itself (plain moves), with exponents and signs among them."""
    rng = random.Random(11)
    lines = []
    for _ in range(4000):
        words = " ".join(rng.choice("XYZEF") + _random_number(rng) for _ in range(rng.randint(1, 4)))
        lines.append(f"{rng.choice(['G0', 'G1', 'g1'])} {words}")
    for line, got in zip(lines, _chunk_words(lines)):
        want = parse_line(line)
        assert _equal(got, (want.code, want.params)), line


def test_an_exponent_is_a_new_word_as_on_the_printer():
    assert parse_line("G1 X9000E-2 Y10 F3000").params == {"X": 9000.0, "E": -2.0, "Y": 10.0, "F": 3000.0}
    assert parse_line("M104 S2000e-1").params == {"S": 2000.0, "E": -1.0}
    assert parse_line("G1 X10*71 Y9000").params == {"X": 10.0}  # nothing after the checksum is sent
    assert _plain_move_words("G1 X9000E-2 Y10") is None  # the journal's fast path leaves it to parse_line
    found = violations("G28\nG90\nG1 X9000E-2 Y10 F3000\nM104 S2000e-1\nG1 X100e-1 Y5")
    assert found == [(3, "volume", "move to X9000 leaves the build volume (0..220 mm)"),
                     (4, "hotend", "hotend temperature 2000 C is above the profile's limit 275 C")]


def test_the_scan_follows_the_nozzle_where_the_fake_printer_puts_it(fake_printer_factory, capsys):
    """A real fake_printer (sent with --force): its M114 is where the scan's machine thinks the nozzle is."""
    fake = fake_printer_factory()
    lines = ["G28", "G90", "G1 X100E-2 Y10 F3000", "G1 Y2e1 X5E3", "G91", "G1 X1.5e1Y-2"]
    assert main(["send", "--port", fake.port, "--force", *lines, "M114"]) == 0
    report = [line for line in capsys.readouterr().out.splitlines() if line.startswith("X:")][-1]
    printer = {k: float(v) for k, v in re.findall(r"([XYZE]):(-?[\d.]+)", report.split("Count")[0])}
    machine = Machine()
    for line in lines:
        cmd = parse_line(line)
        if not machine.apply(cmd.code, cmd.params):
            machine.move(cmd.params)
    assert printer == pytest.approx({"X": 6.5, "Y": 0.0, "Z": 0.0, "E": 4.0})  # "2e1": Y2 E1
    assert printer == pytest.approx({a: machine.pos[a] for a in "XYZE"})


# -- codes the scan does not model ----------------------------------------------------------


@pytest.mark.parametrize("line, kind", [
    ("G5 X1000 Y1000 I1 J1 P1 Q1", "unchecked"),  # Bezier
    ("G5 X10 Y10 I1 J1 P1 Q1", "unchecked"),  # inside at both ends, but the scan cannot follow its curve
    ("G53 G0 X1000", "unchecked"),  # machine coordinates
    ("G6 X100 I1 R1", "unchecked"),  # direct stepper move
    ("G38.2 Z-10", "unchecked"),  # probe move
    ("M206 X50", "unchecked"),  # home offset shifts every later move
    ("M92 X40", "unchecked"),  # steps per mm: a G1 X100 would travel 200 mm
    ("G10 L2 P1 X100", "unchecked"),  # a workspace offset
    ("G55", "unchecked"),
    ("G92.1", "unchecked"),
    ("G18", "unchecked"),  # arcs in the XZ plane
    ("M303 E0 S400 C3", "hotend"),  # PID autotune heats to S
    ("M303 E-1 S150 C3", "bed"),
    ("G10 P0 S400", "hotend"),  # RepRapFirmware tool temperatures
    ("G10 P0 S200 R300", "hotend"),
    ("M568 P0 S300", "hotend"),
    ("M104 S200 B300", "hotend"),  # AUTOTEMP's maximum
])
def test_commands_the_scan_cannot_check_or_that_heat_are_refused(line, kind):
    found = violations(f"G28\nG90\nG1 X10 Y10\n{line}\nG1 X20 Y20")
    assert [(n, k) for n, k, _ in found] == [(4, kind)], found
    if kind == "unchecked":
        assert "does not follow" in found[0][2] and line.split()[0] in found[0][2]


def test_settings_and_codes_without_motion_pass():
    text = ("G28\nG90\nM201 X1000 Y1000 Z200 E5000\nM203 X200 Y200 Z12 E120\nM205 X8.00 Y8.00 Z0.40 E4.50\n"
            "M84 X Y\nM17 Z\nG29\nG17\nG53\nG10\nG11\nG10 S1\nM303 E0 S250 C8\nM303 E-1 S100 C8\nG10 P0 S275 R150\n"
            "M568 P0 S260 R100\nM104 S200 B270\nM104 S200 B\nG10 P0 S\nM303 E S\nG4 P500\nM117 G5 X1000\nG1 X220 Y220\nM84")
    assert violations(text) == []


# -- arcs ------------------------------------------------------------------------------------


def marlin_arc_points(x0, y0, x1, y1, i, j, r, clockwise, turns=0, n=4000):
    """Points along an arc the way Marlin's G2/G3 and plan_arc() draw it (written from its
    description, as an independent check of arc_box): the center, the signed angular travel
    from atan2 of the cross and dot products, a full circle when start and end coincide."""
    if r is not None:
        dx, dy = (x1 - x0) / 2, (y1 - y0) / 2
        half = math.hypot(dx, dy)
        if half == 0 or r == 0:
            return np.array([[x0, y0], [x1, y1]])
        e = -1.0 if clockwise != (r < 0) else 1.0
        h = math.sqrt(max(r * r - half * half, 0.0))
        i, j = dx - dy / half * e * h, dy + dx / half * e * h
    cx, cy = x0 + i, y0 + j
    ra, rb = -i, -j  # the vector from the center to the start
    ta, tb = x1 - cx, y1 - cy
    if abs(x1 - x0) < 1e-6 and abs(y1 - y0) < 1e-6:
        travel = -2 * math.pi if clockwise else 2 * math.pi
    else:
        travel = math.atan2(ra * tb - rb * ta, ra * ta + rb * tb)
        if travel > 0 and clockwise:
            travel -= 2 * math.pi
        elif travel < 0 and not clockwise:
            travel += 2 * math.pi
    travel += math.copysign(2 * math.pi * turns, travel)
    t = np.linspace(0.0, travel, n)
    pts = np.column_stack([cx + ra * np.cos(t) - rb * np.sin(t), cy + ra * np.sin(t) + rb * np.cos(t)])
    return np.vstack([pts, [[x1, y1]]])


def _random_arc(rng: random.Random):
    x0, y0 = rng.uniform(-50, 150), rng.uniform(-50, 150)
    if rng.random() < 0.15:
        x1, y1 = x0, y0  # a full circle
    else:
        x1, y1 = rng.uniform(-50, 150), rng.uniform(-50, 150)
    cw = rng.random() < 0.5
    if rng.random() < 0.4:
        half = math.hypot(x1 - x0, y1 - y0) / 2
        r = rng.choice([1, -1]) * (half + rng.uniform(0, 80))
        return x0, y0, x1, y1, None, None, r, cw
    return x0, y0, x1, y1, rng.uniform(-80, 80), rng.uniform(-80, 80), None, cw


def test_arc_box_is_the_extent_of_the_arc_marlin_draws():
    rng = random.Random(5)
    arcs = [_random_arc(rng) for _ in range(400)]
    x0, y0, x1, y1 = (np.array([a[k] for a in arcs]) for k in range(4))
    ijr = np.array([[np.nan if a[k] is None else a[k] for k in (4, 5, 6)] for a in arcs])
    cw = np.array([a[7] for a in arcs])
    box = np.column_stack(arc_box(x0, y0, x1, y1, ijr, cw, np.zeros(len(arcs))))
    for arc, b in zip(arcs, box):
        pts = marlin_arc_points(*arc)
        want = [pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max()]
        # The box holds every point and is no larger than the sampling's error (a 2-pi/4000 step: < 1e-4 mm).
        assert b[0] <= want[0] + 1e-9 and b[1] >= want[1] - 1e-9 and b[2] <= want[2] + 1e-9 and b[3] >= want[3] - 1e-9
        assert np.allclose(b, want, atol=1e-4), (arc, b, want)


def test_arcs_are_checked_by_their_extent_in_both_readers():
    base = "G28\nG90\nG1 X100 Y100\n"
    bulge = violations(base + "G2 X10 Y10 I500 J0")  # the plain (numpy) path
    assert [(n, k) for n, k, _ in bulge] == [(4, "volume")] and "arc reaches X1100" in bulge[0][2]
    # A P word (full turns) is read by parse_line: the same check.
    assert [n for n, _, _ in violations(base + "G2 X10 Y10 I500 J0 P1")] == [4]
    # Half circles around (60, 100): G3 from (10, 100) goes below (CCW from 180 degrees), G2 back from
    # (110, 100) too (CW from 0 degrees): down to Y50, inside.
    assert violations(base + "G1 X10\nG3 X110 Y100 I50 J0\nG2 X10 Y100 I-50 J0") == []
    # A circle around (30, 100) with radius 40 reaches X-10.
    assert [n for n, _, _ in violations(base + "G1 X70\nG3 X70 Y100 I-40 J0")] == [5]
    # The same extent in inches, relative, and after a G92 shift.
    assert [n for n, _, _ in violations(base + "G20\nG91\nG3 X0 Y0 I-4 J0\nG21")] == [6]  # a 101.6 mm radius
    assert [n for n, _, _ in violations(base + "G92 X0 Y0\nG2 X0 Y0 I0 J-45")] == []  # machine Y 10..100
    assert [n for n, _, _ in violations(base + "G92 X0 Y0\nG2 X0 Y0 I0 J-110")] == [5]
    # R: the short way round stays inside (up to Y213.4); the long way (negative R) bulges out (Y246.6).
    assert violations(base + "G2 X200 Y100 R50.1") == []
    assert violations(base + "G1 X150 Y200\nG2 X200 Y200 R30") == []
    found = violations(base + "G1 X150 Y200\nG2 X200 Y200 R-30")
    assert [n for n, _, _ in found] == [5] and "arc reaches Y246.583" in found[0][2]


@pytest.mark.parametrize("seed", range(2))
def test_random_arcs_are_refused_exactly_when_marlin_would_leave_the_volume(seed):
    rng = random.Random(100 + seed)
    refused = passed = 0
    for _ in range(150):
        x0, y0, x1, y1, i, j, r, cw = _random_arc(rng)
        x0, y0, x1, y1 = (v + 60 for v in (x0, y0, x1, y1))  # both ends inside (10..210)
        pts = marlin_arc_points(x0, y0, x1, y1, i, j, r, cw)
        margin = min(pts[:, 0].min(), pts[:, 1].min(), 220 - pts[:, 0].max(), 220 - pts[:, 1].max())
        if abs(margin) < 0.01:
            continue  # on the edge: within the sampling's error
        word = f"R{r:.6f}" if r is not None else f"I{i:.6f} J{j:.6f}"
        text = f"G28\nG90\nG1 X{x0:.6f} Y{y0:.6f}\n{'G2' if cw else 'G3'} X{x1:.6f} Y{y1:.6f} {word}"
        found = violations(text)
        assert bool(found) == (margin < 0), (text, margin, found)
        refused += margin < 0
        passed += margin > 0
    assert refused > 20 and passed > 20


# -- our own G-code, line ends, quotes -------------------------------------------------------


def test_bare_cr_line_ends_are_line_ends(tmp_path):
    found = violations("G28\rG90\rG1 X10 Y10\rG1 X1000\r\nM104 S999")
    assert [(n, k) for n, k, _ in found] == [(4, "volume"), (5, "hotend")]
    path = tmp_path / "old_mac.gcode"
    path.write_bytes(b"G28\rG90\rG1 X10 Y10\rG1 X20 Y20\rG1 X1000 Y20\r")
    with pytest.raises(GcodeError, match="line 5: move to X1000"):
        check_gcode_file(path, _profile_220())


def _profile_220():
    from fourdmesh.profile import load_profile
    return load_profile("generic_marlin")


def test_a_long_line_is_quoted_short(tmp_path, capsys):
    long_line = "G1 X1000 " + " ".join(f"E{k}" for k in range(1200))
    assert len(long_line) > 5000
    found = list(scan_safety(["G28", long_line], LIMITS))
    assert len(found) == 1 and len(found[0].text) == 80 and found[0].text.endswith("...")
    assert len(str(found[0])) < 200
    path = tmp_path / "long.gcode"
    path.write_text(f"G28\n{long_line}\n")
    with pytest.raises(GcodeError) as err:
        check_gcode_file(path, _profile_220())
    assert len(str(err.value)) < 400
    bad = tmp_path / "bad.gcode"
    bad.write_text("G28\nG1 X Y" + " E1" * 2000 + "\n")
    assert main(["estimate", str(bad)]) == 2
    message = capsys.readouterr().err.strip().splitlines()
    assert len(message) == 1 and "invalid number" in message[0] and len(message[0]) < 400


def test_the_estimate_warns_of_each_finding(tmp_path, capsys):
    path = tmp_path / "review.gcode"
    path.write_text("G28\nG90\nG1 X9000E-2 Y10 F3000\nM104 S2000e-1\nG5 X1000 Y1000 I1 J1 P1 Q1\nG53 G0 X1000\n"
                    "M303 E0 S400 C3\nG10 P0 S400\nG1 X100 Y100\nG2 X10 Y10 I500 J0\n")
    assert main(["estimate", str(path), "--json", "--profile", "generic_marlin"]) == 0
    warnings = json.loads(capsys.readouterr().out)["warnings"]
    assert len(warnings) == 3
    volume, hotend, unchecked = warnings
    assert volume.startswith("2 moves outside the build volume") and "line 3: move to X9000" in volume
    assert hotend.startswith("3 hotend temperatures over the limit") and "line 4: hotend temperature 2000 C" in hotend
    assert unchecked.startswith("2 commands the scan cannot follow") and "line 5: G5 with X/Y" in unchecked


@pytest.mark.parametrize("name, profile_name", [("grid_stacker", "stacker_s4"), ("grid_marlin_hop", "generic_marlin")])
def test_our_golden_gcode_still_passes_clean(name, profile_name):
    from fourdmesh.profile import load_profile
    path = Path(__file__).parent / "data_gcode" / f"{name}.gcode.gz"
    profile = load_profile(profile_name)
    with gzip.open(path, "rt") as fh:
        assert list(scan_safety(fh, limits_from_profile(profile), max_violations=math.inf)) == []
