"""G-code words and the safety scan that guards every file before it is sent."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fourdmesh.errors import GcodeError
from fourdmesh.fabrication.safety import SafetyLimits, check_gcode_file, scan_safety
from fourdmesh.fabrication.tokens import parse_line, strip_comment
from fourdmesh.profile import load_profile

LIMITS = SafetyLimits(x_mm=220, y_mm=220, z_mm=250, hotend_max_c=275, bed_max_c=110)


def problems(text: str) -> list[str]:
    return [f"{v.line_no}:{v.problem}" for v in scan_safety(text.splitlines(), LIMITS)]


def test_parse_words_and_comments():
    cmd = parse_line("G1 X10.5 Y-2 E.25 F5000 ; move (fast)")
    assert cmd.code == "G1" and cmd.params == {"X": 10.5, "Y": -2.0, "E": 0.25, "F": 5000.0}
    assert cmd.text == "G1 X10.5 Y-2 E.25 F5000"
    assert parse_line("  ; only a comment") is None and parse_line("") is None
    home = parse_line("g28 x y")
    assert home.code == "G28" and set(home.params) == {"X", "Y"} and math.isnan(home.params["X"])
    assert parse_line("M117 Hello X99").params == {}  # free text is not parameters
    assert strip_comment("G1 (inline) X1 ;tail") == "G1  X1"


def test_moves_inside_volume_pass():
    assert problems("G28\nG90\nG1 X220 Y220 Z250\nG1 X0 Y0 Z0.2\nM104 S275\nM140 S110") == []


def test_absolute_move_outside_volume():
    assert problems("G28\nG1 X10\nG1 X221 Y5") == ["3:move to X221 leaves the build volume (0..220 mm)"]
    assert problems("G1 Y-0.5")[0].startswith("1:move to Y-0.5")


def test_relative_moves_accumulate():
    text = "G28\nG91\n" + "G1 Z100\n" * 3
    assert problems(text) == ["5:move to Z300 leaves the build volume (0..250 mm)"]


def test_relative_before_known_position_is_not_guessed():
    assert problems("G91\nG1 X-5\nG90\nG1 X5") == []


def test_g92_offsets_logical_coordinates():
    # After G92 X0 at machine X200, logical X30 is machine X230: outside.
    assert problems("G28\nG1 X200\nG92 X0\nG1 X15\nG1 X30") == ["5:move to X30 leaves the build volume (0..220 mm)"]


def test_temperatures_above_limits():
    assert problems("M104 S276") == ["1:hotend temperature 276 C is above the profile's limit 275 C"]
    assert problems("M190 R111")[0].startswith("1:bed temperature 111 C")
    assert problems("M109 S200\nM140 S60") == []


def test_check_file_refuses_unsafe_binary_and_missing(tmp_path):
    profile = load_profile("generic_marlin")
    good = tmp_path / "good.gcode"
    good.write_text("G28\nG1 X10 Y10 Z0.2 F3000\n")
    check_gcode_file(good, profile)
    bad = tmp_path / "bad.gcode"
    bad.write_text("G28\nG1 X500\n")
    with pytest.raises(GcodeError, match=r"bad.gcode: line 2: move to X500 .*--force"):
        check_gcode_file(bad, profile)
    binary = tmp_path / "image.gcode"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(GcodeError, match="looks binary"):
        check_gcode_file(binary, profile)
    with pytest.raises(GcodeError, match="no such file"):
        check_gcode_file(tmp_path / "missing.gcode", profile)
    with pytest.raises(GcodeError, match="is a folder"):
        check_gcode_file(tmp_path, profile)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=80))
def test_parser_never_crashes(line):
    cmd = parse_line(line)
    assert cmd is None or isinstance(cmd.params, dict)
    list(scan_safety([line], LIMITS))


def test_scan_reads_the_command_of_a_host_logs_numbered_line():
    limits = SafetyLimits(220, 220, 250, 275, 110)
    found = [str(v) for v in scan_safety(["G28", "N5 M104 S999*7", "N6 G1 X9999*3", "N7 M140 S60*9"], limits)]
    assert len(found) == 2 and found[0].startswith("line 2: hotend temperature 999 C")
    assert found[1].startswith("line 3: move to X9999 leaves the build volume")


@pytest.mark.parametrize("seed", range(3))
def test_the_array_number_reader_reads_as_float_does(seed):
    """wordnumbers.read_numbers (digits two at a time in bytes, then a division by a power of
    ten) against float() on random words of 1 to 16 digits, a point anywhere or none, a minus,
    and some that are not numbers: the same value, bit for bit and sign of zero, or refused."""
    import random
    import re

    import numpy as np

    from fourdmesh.fabrication.wordnumbers import read_numbers

    rng = random.Random(seed)
    words = []
    for _ in range(20000):
        digits = "".join(rng.choice("0123456789") for _ in range(rng.randint(1, 16)))
        at = rng.randint(0, len(digits))
        t = digits if rng.random() < 0.2 else digits[:at] + "." + digits[at:]
        t = ("-" if rng.random() < 0.4 else "") + t + (rng.choice(["-", ".", "x", "e5"]) if rng.random() < 0.03 else "")
        words.append("X" + t)
    data = (" ".join(words) + "\n").encode()
    b = np.frombuffer(data, np.uint8)
    starts = np.concatenate([[0], np.flatnonzero(b == 32) + 1])
    values, bad, _, _ = read_numbers(b, starts + 1, np.array([len(w) - 1 for w in words]), np.ones(len(words), bool))
    number = re.compile(r"-?(?:\d+\.?\d*|\.\d+)$")
    read = 0
    for k, w in enumerate(words):
        t = w[1:]
        good = bool(number.match(t)) and sum(c.isdigit() for c in t) <= 15
        assert good == (not bad[k]), w
        if good:
            assert values[k] == float(t) and math.copysign(1, values[k]) == math.copysign(1, float(t)), w
            read += 1
    assert read > 10000
