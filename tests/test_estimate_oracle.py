"""The estimator's arrays (a CommandTable per chunk, modes and stops inside the runs, M204/M220
forward-filled) against a reader that takes one line at a time: parse_line's grammar, Machine.move
and .apply, one planner call per move, a flush per stop, limits set as each command comes.

The random programs mix everything the reader follows with what it skips: G20 inches, G91/M83,
G92, G28 with and without axes, host-log lines with N numbers and checksums, bare modal moves,
lower case, comments, arcs by R and by I J, dwells, heaters with and without a target, CRLF and
bare CR line ends (read from a file, through the byte reader)."""

from __future__ import annotations

import math
import random
import re

import pytest
from test_estimate_events import jerk_profile

from fourdmesh.errors import GcodeError
from fourdmesh.fabrication.estimate import (AMBIENT_C, BED_HEAT_C_PER_S, DEFAULT_FEED_MM_MIN, HOTEND_HEAT_C_PER_S,
                                            estimate_file, estimate_lines)
from fourdmesh.fabrication.machine import Machine
from fourdmesh.fabrication.planner import MotionLimits, Planner
from fourdmesh.fabrication.tokens import parse_line, strip_line_number
from fourdmesh.profile import load_profile


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


# -- the one-line-at-a-time reader ---------------------------------------------------------


def _setting(lim: MotionLimits, code: str, p: dict) -> None:
    """Marlin's M201/M203/M204/M205/M220, one command."""
    if code == "M204":
        if "S" in p:
            lim.print_accel = lim.travel_accel = p["S"]
        lim.print_accel = p.get("P", lim.print_accel)
        lim.travel_accel = p.get("T", lim.travel_accel)
        lim.retract_accel = p.get("R", lim.retract_accel)
    elif code in ("M201", "M203"):
        table = lim.max_accel if code == "M201" else lim.max_feed
        for axis in "XYZE":
            if p.get(axis, 0) > 0:
                table[axis] = p[axis]
    elif code == "M205":
        if p.get("J", 0) > 0:
            lim.junction_dev = p["J"]
        for axis in "XYZE":
            if lim.jerk is not None and p.get(axis, 0) > 0:
                lim.jerk[axis] = p[axis]
    elif code == "M220" and p.get("S", 0) > 0:
        lim.feed_percent = p["S"]


def _arc_length(code: str, p: dict, scale: float, dx: float, dy: float) -> tuple[float, float]:
    """An arc as one move along its chord with the arc's length (as the estimator plans it)."""
    chord = math.hypot(dx, dy)
    i, j, r = (p.get(w, math.nan) * scale for w in "IJR")
    if not math.isnan(r):
        r = abs(r)
        sweep = 2 * math.asin(min(1.0, chord / (2 * r))) if r > 0 else 0.0
    else:
        i, j = (0.0 if math.isnan(v) else v for v in (i, j))
        r = math.hypot(i, j)
        a0, a1 = math.atan2(-j, -i), math.atan2(dy - j, dx - i)
        sweep = ((a1 - a0) if code == "G3" else (a0 - a1)) % (2 * math.pi)
        sweep = 2 * math.pi if sweep < 1e-9 else sweep
    length = r * sweep
    if chord < 1e-9:
        return length, 0.0
    return dx / chord * length, dy / chord * length


def one_at_a_time(lines: list[str], profile, every: int) -> dict:
    planner = Planner(MotionLimits.from_profile(profile), profile.motion.planner_moves)
    machine = Machine()
    heat = []  # (code, target, clock key)
    out = {"filament_mm": 0.0, "travel_mm": 0.0, "extrude_mm": 0.0, "dwell_s": 0.0, "moves": 0, "heat_waits": 0}
    change = colon = z_layers = 0
    top_z = -math.inf
    for n, raw in enumerate(lines):
        if every and n and n % every == 0:
            planner.mark(n)
        if ";" in raw:
            comment = raw.split(";", 1)[1]
            for kind in ("_CHANGE", ":"):
                if re.match(r"[ \t]*LAYER" + re.escape(kind), comment):
                    planner.mark(n)
                    change, colon = change + (kind == "_CHANGE"), colon + (kind == ":")
        cmd = parse_line(raw)
        if cmd is not None and not cmd.code and cmd.text[:1] in "Nn":
            cmd = parse_line(strip_line_number(cmd.text))
            cmd = None if cmd is None or cmd.text[:1] in "Nn" else cmd
        if cmd is None:
            continue
        code, p = cmd.code, cmd.params
        if not code and cmd.text[0] in "XYZEFxyzef" and all(math.isfinite(v) for v in p.values()):
            code = "G1"  # a bare modal move
        if code in ("G0", "G1", "G2", "G3"):
            if not all(math.isfinite(v) for v in p.values()):
                raise GcodeError(f"line {n + 1}: a move with a missing or invalid number")
            dx, dy, dz, de = machine.move(p)
            if code in ("G2", "G3") and any(w in p for w in "IJR"):
                dx, dy = _arc_length(code, p, machine.scale, dx, dy)
            if dx or dy or dz or de:
                out["moves"] += 1
                out["filament_mm"] += de
                xyz = math.sqrt(dx * dx + dy * dy + dz * dz)
                printing = de > 0 and xyz > 0
                out["extrude_mm" if printing else "travel_mm"] += xyz
                z = machine.pos["Z"]
                if printing and z > top_z + 1e-6:
                    top_z, z_layers = z, z_layers + 1
                feed = machine.feed_mm_min if machine.feed_mm_min is not None else DEFAULT_FEED_MM_MIN
                planner.add(dx, dy, dz, de, feed / 60.0)
        elif code in ("G90", "G91", "M82", "M83", "G20", "G21", "G92", "G28"):
            machine.apply(code, p)
            if code == "G28":
                planner.flush()
        elif code == "G4":
            d = p["S"] if "S" in p else p.get("P", 0.0) / 1000.0
            d = d if d > 0 else 0.0
            out["dwell_s"] += d
            planner.dwell(d)
        elif code in ("M400", "G29"):
            planner.flush()
        elif code in ("M104", "M109", "M140", "M190"):
            target = p.get("S", p.get("R"))
            if target is None or math.isnan(target):
                continue
            if code in ("M109", "M190"):
                planner.flush()
                out["heat_waits"] += 1
            heat.append((code, target, len(heat)))
            planner.clock(len(heat) - 1)
        elif code in ("M201", "M203", "M204", "M205", "M220"):
            _setting(planner.limits, code, p)
    planner.flush()
    # The heaters: ramps at the assumed rates from each command's time; a wait delays what follows.
    state = {"hotend": [AMBIENT_C, AMBIENT_C, 0.0], "bed": [AMBIENT_C, AMBIENT_C, 0.0]}
    rate = {"hotend": HOTEND_HEAT_C_PER_S, "bed": BED_HEAT_C_PER_S}
    heat_s = 0.0
    for code, target, key in heat:
        now = planner.clock_times[key] + heat_s
        name = "hotend" if code in ("M104", "M109") else "bed"
        temp, old, since = state[name]
        step = rate[name] * max(0.0, now - since)
        temp = min(old, temp + step) if old >= temp else max(old, temp - step)
        state[name] = [temp, target, now]
        if code in ("M109", "M190"):
            heat_s += max(0.0, target - temp) / rate[name]
    out.update(time_s=planner.time_s, heat_up_s=heat_s, layers=max(change, colon) or z_layers,
               checkpoints=sorted(planner.checkpoints), lines=len(lines))
    out["filament_mm"] = max(0.0, out["filament_mm"])
    return out


# -- random programs -------------------------------------------------------------------------


def _num(rng, lo, hi, digits=3):
    return f"{rng.uniform(lo, hi):.{digits}f}"


def random_program(rng: random.Random, n: int) -> list[str]:
    out = ["G28", "G90", "M82", "G92 E0"]
    e = 0.0
    while len(out) < n:
        r = rng.random()
        if r < 0.45:
            e += rng.uniform(0, 0.4)
            words = [f"X{_num(rng, 5, 200)}", f"Y{_num(rng, 5, 200)}", f"E{e:.5f}"]
            if rng.random() < 0.3:
                words.append(f"F{rng.choice([600, 1800, 4800, 9000])}")
            rng.shuffle(words)
            out.append(rng.choice(["G1 ", "G1 ", "g1 ", "G01 "]) + " ".join(words))
        elif r < 0.5:
            out.append(f"G0 X{_num(rng, 0, 200)} Y{_num(rng, 0, 200)}" + rng.choice(["", " ; travel", " F9000"]))
        elif r < 0.55:
            out.append(f"N{rng.randint(0, 99999)} G1 X{_num(rng, 5, 200, 2)} Y{_num(rng, 5, 200, 2)}"
                       f"*{rng.randint(0, 255)}")
        elif r < 0.58:
            out.append(f"X{_num(rng, 5, 200)} Y{_num(rng, 5, 200)}" + rng.choice(["", " ; bare"]))
        elif r < 0.62:
            out.append(rng.choice([f"G2 X{_num(rng, 5, 100)} Y{_num(rng, 5, 100)} R{_num(rng, 2, 40)}",
                                   f"G3 X{_num(rng, 5, 100)} Y{_num(rng, 5, 100)} I{_num(rng, -5, 5)} J{_num(rng, -5, 5)}",
                                   f"G2 X{_num(rng, 5, 100)} I{_num(rng, -5, 5)} E{e:.4f}"]))
        else:
            out.append(rng.choice([
                "G91", "G90", "M83", "M82", "G20", "G21", "G21", "G92 E0", "G92 X10 Y10", "G92 Z0.3 E2", "G92 X",
                "G28", "G28 X", "G28 X Y", "g28 y", "G4 P40", "G4 S0.25", "G4 S", "G4", "M400", "G29",
                f"M104 S{rng.randint(180, 240)}", f"M109 S{rng.randint(180, 240)}", "M109 R200", "M104", "M109", "M190 T0",
                "M140 S60", f"M190 S{rng.randint(40, 70)}", f"M204 P{rng.choice([500, 900])} T1500", "M204 S700",
                "M204 R2000", f"M220 S{rng.choice([80, 100, 125])}", "M220 S0", "M201 X800 Y800", "M203 X150",
                "M205 J0.02", "M205 X8 Y8", f"N{rng.randint(0, 99)} M104 S210*7", f"N{rng.randint(0, 9)}",
                "N3 N4 G1 X5", "n12 g91*3", "G1 X20 Y20 (a note) E0", "G1 Z0.6 F600", "G1 Z0.2", "G1 E-0.8 F2400",
                "M106 S128", "M117 Hello X99 ; 50%", "M73 P5 R2", "T0", "M105", "G92.1", "M862.3 P \"MK3\"",
                ";LAYER_CHANGE", f";LAYER:{len(out)}", "; just a comment *42", "", "  ", "\t;TYPE:WALL",
                "G1 X30;no space", "G1 X31*5", "G1 F3000"]))
    return out[:n]


def _same(got, want: dict, label=""):
    for name in ("time_s", "filament_mm", "travel_mm", "extrude_mm", "heat_up_s", "dwell_s"):
        assert getattr(got, name) == pytest.approx(want[name], rel=1e-9, abs=1e-9), (label, name)
    assert (got.moves, got.layers, got.heat_waits, got.lines) == \
        (want["moves"], want["layers"], want["heat_waits"], want["lines"]), label
    assert [c[0] for c in got.checkpoints] == [c[0] for c in want["checkpoints"]], label
    assert [c[1] for c in got.checkpoints] == pytest.approx([c[1] for c in want["checkpoints"]], rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_the_arrays_read_a_program_as_one_line_at_a_time(profile, seed):
    prof = jerk_profile(profile) if seed % 2 else profile
    lines = random_program(random.Random(seed), 700)
    want = one_at_a_time(lines, prof, 53)
    got = estimate_lines(lines, prof, checkpoint_every=53)
    _same(got, want, seed)
    assert got.moves > 300 and got.heat_waits > 3 and got.dwell_s > 0 and got.heat_up_s > 0


@pytest.mark.parametrize("end", ["\r\n", "\r", "\n"])
def test_a_file_with_any_line_end_reads_as_its_lines(profile, tmp_path, end):
    lines = random_program(random.Random(len(end) + 10), 600)
    path = tmp_path / "p.gcode"
    path.write_bytes((end.join(lines) + end).encode())
    want = one_at_a_time(lines, profile, 40)
    _same(estimate_file(path, profile, checkpoint_every=40), want, end)


def test_numbered_and_bare_lines_are_the_moves_they_carry(profile):
    plain = ["G28", "G90", "G1 X10 Y5 F3000", "G1 X20", "G91", "G1 Y5", "G90", "M104 S200", "G1 X5 Y5 E1"]
    host = ["N1 G28*1", "N2 G90*2", "N3 G1 X10 Y5 F3000*99", "X20", "n4 g91*0", "Y5 ; bare, relative", "N5 G90",
            "N6 M104 S200*31", "N7 G1 X5 Y5 E1*12"]
    a, b = estimate_lines(plain, profile), estimate_lines(host, profile)
    assert (a.time_s, a.moves, a.travel_mm, a.extrude_mm) == (b.time_s, b.moves, b.travel_mm, b.extrude_mm)
    assert b.moves == 4 and b.extrude_mm > 0


def test_a_move_without_a_number_is_refused_on_its_line(profile):
    for lines, no, text in ((["G28", "G1 X10", "G1 X"], 3, "G1 X"), (["G28", "N9 G1 Y*4"], 2, "G1 Y"),
                            (["G90", "G1 X1 S"], 2, "G1 X1 S"), (["G90", "G1 X1 X (c)"], 2, "G1 X1 X")):
        with pytest.raises(GcodeError, match=rf"line {no}: a move with a missing or invalid number \({re.escape(text)}\)"):
            estimate_lines(lines, profile)


def test_a_file_that_is_not_utf8_late_in_the_file_is_refused(profile, tmp_path):
    path = tmp_path / "bad.gcode"
    path.write_bytes(b"G28\n" + b"G1 X1 Y1\n" * 60000 + b"; \xff\xfe\n")
    with pytest.raises(GcodeError, match="bad.gcode: not UTF-8/ASCII text"):
        estimate_file(path, profile)
    path.write_bytes("G28\n; Düse 0.8 mm\nG1 X5\n".encode())
    assert estimate_file(path, profile).moves == 1


def test_memory_of_a_command_heavy_file_stays_bounded(profile, tmp_path, monkeypatch):
    """Commands (not only moves) go through the arrays a chunk at a time; what waits for the
    planner (heater clocks, stops' pads) waits at most a batch: both shrunk here to show it."""
    import tracemalloc

    from fourdmesh.fabrication import planner, tokens

    monkeypatch.setattr(tokens, "CHUNK_BYTES", 1 << 14)
    monkeypatch.setattr(planner, "_BATCH", 1024)

    def peak(n):
        path = tmp_path / f"c{n}.gcode"
        body = "".join(f"G1 X{i % 50} Y{i % 7} E0.1 F3000\nM204 S{500 + i % 3}\nG4 P1\nM104 S{200 + i % 9}\n"
                       f"N{i} G92 E0*5\n" for i in range(n))
        path.write_text("G28\nM83\n" + body)
        tracemalloc.start()
        estimate_file(path, profile, checkpoint_every=0)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    small, big = peak(2_000), peak(16_000)
    assert big < 2 * small + 300_000


def test_commands_as_arrays_equal_the_parser_line_by_line():
    """The tokeniser's CommandTable rows (and what it leaves to the parser) against parse_line of
    each line, as the estimator reads it (line numbers and checksums cut, bare moves)."""
    from fourdmesh.fabrication.tokens import read_program

    for seed in range(3):
        lines = random_program(random.Random(100 + seed), 1500)
        (chunk,) = read_program(lines, as_run=True)
        t = chunk.table
        rows = {int(i): j for j, i in enumerate(t.line.tolist())}
        parsed = dict(chunk.parsed)
        for i, line in enumerate(lines):
            cmd = parse_line(line)
            if cmd is not None and not cmd.code and cmd.text[:1] in "Nn":
                inner = parse_line(strip_line_number(cmd.text))
                cmd = inner if inner is not None and inner.text[:1] not in "Nn" else cmd
            if chunk.code[i] >= 0:
                assert cmd.code in (f"G{chunk.code[i]}", ""), line
                words = {c: v for c, v in zip("XYZEFIJR", chunk.words[i].tolist()) if not math.isnan(v)}
                assert words == {k: v for k, v in cmd.params.items()}, line
            elif i in rows:
                j = rows[i]
                assert (t.name(j), t.params(j)) == (cmd.code, cmd.params), line
                assert chunk.data[t.span[j, 0]:t.span[j, 1]].decode().strip() == cmd.text, line
            elif chunk.code[i] == -1:
                assert parsed[i] == parse_line(line), line
            else:
                assert chunk.code[i] == -2 and (cmd is None or cmd.text[:1] in "Nn"), line
        assert len(t) > 200 and (chunk.code >= 0).sum() > 600
        # Default reading (the safety scan's): the same commands, as parse_line gives them.
        (plain,) = read_program(lines)
        assert [c for c in plain.commands] == [(i, parse_line(line)) for i, line in enumerate(lines)
                                               if plain.code[i] == -1]
        for i, line in enumerate(lines):
            if plain.code[i] >= 0:  # no line number, checksum or bare move among them
                assert parse_line(line).code == f"G{plain.code[i]}", line
