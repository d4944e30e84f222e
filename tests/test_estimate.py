"""The time estimator against closed-form motion, and its bookkeeping."""

from __future__ import annotations

import json
import math
import tracemalloc

import pytest

from fourdmesh.cli import main
from fourdmesh.errors import GcodeError
from fourdmesh.fabrication.planner import trapezoid_time_s
from fourdmesh.fabrication.estimate import (
    AMBIENT_C, BED_HEAT_C_PER_S, HOTEND_HEAT_C_PER_S, estimate_file, estimate_lines,
)
from fourdmesh.profile import load_profile


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")  # travel accel 2000, print accel 1200, JD 0.05, z 10 mm/s


def with_motion(profile, **changes):
    return profile.model_copy(update={"motion": profile.motion.model_copy(update=changes)})


def est(lines, profile, **kw):
    return estimate_lines(["G90", "M83", "G92 E0", *lines], profile, **kw)


def ramp(length, v0, v1, vc, a):
    """Closed-form trapezoid that reaches cruise (the test's own, not the module's)."""
    d_acc, d_dec = (vc ** 2 - v0 ** 2) / (2 * a), (vc ** 2 - v1 ** 2) / (2 * a)
    assert d_acc + d_dec <= length
    return (vc - v0) / a + (vc - v1) / a + (length - d_acc - d_dec) / vc


def test_one_long_move_is_length_over_speed_plus_speed_over_accel(profile):
    v, a, length = 9000 / 60, 2000.0, 400.0  # a travel: M204 T
    e = est([f"G0 X{length} F9000"], profile)
    assert e.time_s == pytest.approx(length / v + v / a, rel=1e-9)
    assert e.moves == 1


def test_one_short_move_never_reaches_cruise(profile):
    a, length = 2000.0, 1.0  # reaching 150 mm/s would need 11 mm
    e = est(["G0 X1 F9000"], profile)
    assert e.time_s == pytest.approx(2 * math.sqrt(length / a), rel=1e-9)


def test_printing_moves_use_the_print_acceleration(profile):
    v, a = 5000 / 60, 1200.0
    e = est(["G1 X200 E5 F5000"], profile)
    assert e.time_s == pytest.approx(200 / v + v / a, rel=1e-9)
    override = est(["M204 P500", "G1 X200 E5 F5000"], profile)
    assert override.time_s == pytest.approx(200 / v + v / 500, rel=1e-9)


def test_a_90_degree_corner_runs_at_the_junction_deviation_speed(profile):
    v, a, jd = 6000 / 60, 2000.0, 0.05
    sin_half = math.sin(math.radians(90) / 2)
    v_junction = math.sqrt(a * jd * sin_half / (1 - sin_half))  # Marlin: v^2 = a * R
    expected = ramp(100, 0, v_junction, v, a) + ramp(100, v_junction, 0, v, a)
    e = est(["G0 X100 F6000", "G0 X100 Y100"], profile)
    assert e.time_s == pytest.approx(expected, rel=1e-9)
    # Straight on: no slow-down at the joint, the same as one 200 mm move.
    straight = est(["G0 X100 F6000", "G0 X200"], profile)
    assert straight.time_s == pytest.approx(200 / v + v / a, rel=1e-9)
    # A reversal stops dead.
    back = est(["G0 X100 F6000", "G0 X0"], profile)
    assert back.time_s == pytest.approx(2 * (100 / v + v / a), rel=1e-4)  # Marlin's 0.05 mm/s floor


def test_classic_jerk_corner(profile):
    jerk = profile.motion.max_feedrate_mm_s.model_copy(update={"x": 10, "y": 10, "z": 0.4, "e": 5})
    prof = with_motion(profile, junction_deviation_mm=None, jerk_mm_s=jerk)
    v, a = 100.0, 2000.0
    # Start and corner at the jerk speed (the X component drops from 100 to 0 -> factor 10/100).
    expected = ramp(100, 10, 10, v, a) + ramp(100, 10, 0, v, a)
    e = est(["G0 X100 F6000", "G0 X100 Y100"], prof)
    assert e.time_s == pytest.approx(expected, rel=1e-9)


def test_raster_of_short_lines_is_far_slower_than_length_over_feed(profile):
    # 4 mm rows 0.9 mm apart (a passive end block across a narrow beam) at 5000 mm/min.
    lines, y = ["G1 X0 Y0 F5000"], 0.0
    for row in range(200):
        x = 4.0 if row % 2 == 0 else 0.0
        lines.append(f"G1 X{x} E0.3")
        y += 0.9
        lines.append(f"G1 Y{y:.1f} E0.04")
    e = est(lines, profile)
    naive = 200 * (4.0 + 0.9) / (5000 / 60)
    assert 2.0 <= e.time_s / naive <= 3.0
    # A planner window of 1000 moves instead of 16 changes it by under 1 %.
    long = est(lines, profile, window=1000)
    assert long.time_s == pytest.approx(e.time_s, rel=0.01)


def test_window_matters_only_for_long_smooth_runs(profile):
    # 400 collinear 0.5 mm pieces: 16 moves of look-ahead (8 mm) cannot reach 250 mm/s
    # cruise between stops, a long window can. Both must stay within physics.
    lines = [f"G0 X{0.5 * (i + 1):.1f} F15000" for i in range(400)]
    short, long = est(lines, profile), est(lines, profile, window=1000)
    one_move = 200 / 250 + 250 / 2000
    assert long.time_s == pytest.approx(one_move, rel=1e-6)
    assert short.time_s > long.time_s


def test_axis_limits_cap_speed_and_acceleration(profile):
    # Z: 10 mm/s and 100 mm/s^2 in the Stacker profile, whatever F says.
    e = est(["G1 Z5 F6000"], profile)
    assert e.time_s == pytest.approx(5 / 10 + 10 / 100, rel=1e-9)
    # M203 lowers the X limit.
    m203 = est(["M203 X50", "G0 X300 F9000"], profile)
    assert m203.time_s == pytest.approx(300 / 50 + 50 / 2000, rel=1e-9)


def test_extrusion_only_moves_and_dwell(profile):
    v, a = 2400 / 60, 5000.0  # E axis acceleration for retracts
    e = est(["G1 E-1.5 F2400"], profile)
    assert e.time_s == pytest.approx(1.5 / v + v / a, rel=1e-9)
    assert e.filament_mm == 0.0
    dwell = est(["G0 X10 F6000", "G4 P500", "G4 S2", "G0 X20"], profile)
    one = est(["G0 X10 F6000"], profile).time_s
    assert dwell.time_s == pytest.approx(2 * one + 2.5, rel=1e-9)  # G4 stops the planner too
    assert dwell.dwell_s == pytest.approx(2.5)


def test_heat_up_is_counted_apart(profile):
    e = est(["M140 S60", "M104 S215", "G28", "M190 S60", "M109 S215", "G0 X100 F6000"], profile)
    bed_s = (60 - AMBIENT_C) / BED_HEAT_C_PER_S
    # The hotend heated alongside the bed; it waits only for the rest.
    hot_s = max(0.0, 215 - (AMBIENT_C + HOTEND_HEAT_C_PER_S * bed_s)) / HOTEND_HEAT_C_PER_S
    assert e.heat_up_s == pytest.approx(bed_s + hot_s)
    assert e.heat_waits == 2
    assert e.time_s == pytest.approx(est(["G0 X100 F6000"], profile).time_s)
    assert e.total_s == pytest.approx(e.time_s + e.heat_up_s)


def test_filament_absolute_and_relative_e_modes(profile):
    rel = estimate_lines(["M83", "G1 X10 E1 F3000", "G1 E-0.5", "G1 E0.5", "G1 X20 E2"], profile)
    assert rel.filament_mm == pytest.approx(3.0)
    absolute = estimate_lines(["M82", "G92 E0", "G1 X10 E1 F3000", "G1 X20 E3", "G92 E0", "G1 X30 E2"], profile)
    assert absolute.filament_mm == pytest.approx(5.0)
    inches = estimate_lines(["G20", "G91", "G1 X1 F60"], profile)  # 25.4 mm at 25.4 mm/s
    assert inches.travel_mm == pytest.approx(25.4)


def test_checkpoints_every_n_lines_and_at_layers(profile):
    lines = ["G90", "M83"]
    for layer in range(5):
        lines += [";LAYER_CHANGE", f";LAYER:{layer}", f"G1 Z{0.2 * (layer + 1):.1f} F600"]
        lines += [f"G1 X{50 * (i % 2)} Y{i} E1 F3000" for i in range(40)]
    e = estimate_lines(lines, profile, checkpoint_every=50)
    at = dict(e.checkpoints)
    layer_lines = [i for i, l in enumerate(lines) if l.startswith(";LAYER:")]
    assert set(layer_lines) <= set(at)
    assert {50, 100, 150, 200} <= set(at)
    times = [t for _, t in e.checkpoints]
    assert times == sorted(times) and times[-1] <= e.time_s
    assert at[layer_lines[0]] == 0.0
    # A layer's checkpoint is the time of everything before it.
    before = estimate_lines(lines[:layer_lines[2]], profile)
    assert at[layer_lines[2]] == pytest.approx(before.time_s, rel=0.02)
    assert e.layers == 5


def test_layers_without_comments_are_counted_from_z(profile):
    lines = ["G90", "M83"]
    for k in range(7):
        lines += [f"G1 Z{0.2 * (k + 1):.1f} F600", "G1 X10 E1 F3000", "G1 X0 E1"]
    assert estimate_lines(lines, profile).layers == 7


def test_streams_in_constant_memory(profile, tmp_path, monkeypatch):
    """Memory is bounded by the chunk and the batches, not by the file: shrunk here to show it."""
    from fourdmesh.fabrication import planner, tokens as gcode_tokens

    monkeypatch.setattr(gcode_tokens, "CHUNK_BYTES", 1 << 14)
    monkeypatch.setattr(planner, "_BATCH", 1024)

    def peak(n):
        path = tmp_path / f"r{n}.gcode"
        with open(path, "w") as fh:
            fh.write("G90\nM83\n")
            for i in range(n):
                fh.write(f"G1 X{(i % 2) * 20} Y{i * 0.01:.2f} E0.5 F3000\n")
        tracemalloc.start()
        estimate_file(path, profile, checkpoint_every=0)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    small, big = peak(2_000), peak(20_000)
    assert big < 2 * small + 200_000


def test_bad_files_give_one_line(profile, tmp_path):
    with pytest.raises(GcodeError, match="no such file"):
        estimate_file(tmp_path / "missing.gcode", profile)
    binary = tmp_path / "b.gcode"
    binary.write_bytes(b"\x00\x01\x02G1")
    with pytest.raises(GcodeError, match="binary"):
        estimate_file(binary, profile)
    words = tmp_path / "w.gcode"
    words.write_text("hello world\nthis is not g-code\n")
    with pytest.raises(GcodeError, match="no G-code commands"):
        estimate_file(words, profile)
    nan = tmp_path / "n.gcode"
    nan.write_text("G90\nG1 X10 F3000\nG1 Xabc\n")
    with pytest.raises(GcodeError, match="line 3"):
        estimate_file(nan, profile)


def test_cli_prints_figures_and_json(tmp_path, capsys):
    path = tmp_path / "t.gcode"
    path.write_text("M190 S60\nG90\nM83\n;LAYER:0\nG1 Z0.2 F600\nG1 X100 E3 F3000\nG1 Y100 E3\n")
    assert main(["estimate", str(path)]) == 0
    out = capsys.readouterr().out
    assert "time:" in out and "filament:" in out and "layers:    1" in out and "heat-up:" in out
    assert main(["estimate", str(path), "--profile", "generic_marlin", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["filament_mm"] == pytest.approx(6.0) and data["moves"] == 3 and data["layers"] == 1
    assert data["heat_up_s"] > 0 and data["profile"] == "Generic Marlin 2"
    assert main(["estimate", str(tmp_path / "none.gcode")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such file" in err


def test_trapezoid_helper_is_symmetric_and_continuous():
    a, vc = 1000.0, 100.0
    full = trapezoid_time_s(10.0, 0, 0, vc, a)  # exactly reaches cruise
    assert full == pytest.approx(2 * vc / a)
    assert trapezoid_time_s(10.0 - 1e-9, 0, 0, vc, a) == pytest.approx(full, rel=1e-6)
    assert trapezoid_time_s(5.0, 20, 60, vc, a) == pytest.approx(trapezoid_time_s(5.0, 60, 20, vc, a))


def test_cli_warns_once_per_kind_of_unsafe_gcode_and_still_answers(tmp_path, capsys):
    """What print refuses (outside the volume, over a temperature limit), estimate says in one
    line per kind, with the count and the first line, and exits 0; a safe file gets no word."""
    path = tmp_path / "unsafe.gcode"
    path.write_text("G28\nG90\nM104 S999\nG1 X1000000000 F3000\nG1 X10 Y10\nG1 X300\nM140 S200\nM109 S300\n"
                    "G20\nG1 X100\nG21\nG91\nG1 Y-50\n")
    assert main(["estimate", str(path)]) == 0  # stacker_s4: 520 x 320 mm, hotend 285 C, bed 100 C
    captured = capsys.readouterr()
    warnings = [l for l in captured.err.splitlines() if "warning" in l]
    assert len(warnings) == 3 and "time:" in captured.out
    volume, hotend, bed = warnings
    assert "3 moves outside the build volume" in volume and "line 4: move to X1e+09" in volume
    assert "2 hotend temperatures over the limit" in hotend and "line 3" in hotend and "999 C" in hotend
    assert "1 bed temperature over the limit" in bed and "line 7" in bed
    assert main(["estimate", str(path), "--json", "--profile", "generic_marlin"]) == 0  # 220 mm, X300 too
    data = json.loads(capsys.readouterr().out)
    assert len(data["warnings"]) == 3 and data["warnings"][0].startswith("4 moves outside the build volume")
    safe = tmp_path / "safe.gcode"
    safe.write_text("G28\nG90\nM104 S215\nM140 S60\nG1 X100 Y100 F3000\nG91\nG1 X-50\n")
    assert main(["estimate", str(safe), "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["warnings"] == [] and "warning" not in out.err
