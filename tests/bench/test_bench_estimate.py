"""``estimate FILE`` against a plain Python loop that splits every line of the same file.

    python3 -m pytest -m bench -s -q tests/bench/test_bench_estimate.py

Issue 14's figure: the estimate of any file within 3x the reference, measured in the same run
(the machine is shared and noisy), on these inputs:

* ``pattern``: the pattern.gcode of ``fourdmesh design sample:leaf`` (436k lines);
* ``raster``: 300k lines as fourdmesh writes them -- short serpentine rows, links, retracts,
  Z hops, layer comments and M73 progress;
* ``sliced``: 300k lines as a slicer with arc fitting writes them (PrusaSlicer-like):
  ``;TYPE:``/``;WIDTH:`` comments, G2/G3 with I/J, moves with F first or last, ``G1 F`` alone,
  M204 per feature, M106 fan and ``G92 E0`` with absolute E every layer;
* ``cura``: Cura-like, CRLF line ends, ``;MESH:`` comments, ``G0 F.. X..`` travels with
  trailing comments, M106/M107, tool changes, M117;
* ``relative``: G91/M83 moves, G2/G3 by R and I/J, G92 X0 Y0 E0 resets, G4 dwells, M204 S,
  M220 and G90 stretches -- a followed command every sixth line;
* ``commands``: two lines in three not a move: M117 text, M73, M105, M106, M104, comments,
  blank lines, host-log ``N.. *cs`` lines, lower-case and bare modal moves.

And an independent check, when a Klipper checkout is at hand: the same moves through
Klipper's own planner (``klippy.py`` in batch mode, a host-process MCU dictionary), with the
same limits (Klipper's square corner velocity set to give Marlin's junction deviation at the
acceleration used)::

    git clone <klipper>; cd klipper; echo CONFIG_MACH_LINUX=y > .config; make olddefconfig; make
    FOURDMESH_KLIPPER=$PWD FOURDMESH_KLIPPER_PYTHON=<python with cffi greenlet jinja2> \
        python3 -m pytest -m bench -s -q tests/bench/test_bench_estimate.py -k klipper
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import time

import numpy as np
import pytest

from fourdmesh.fabrication.estimate import estimate_file, estimate_lines
from fourdmesh.profile import load_profile

pytestmark = pytest.mark.bench
N_LINES = 300_000


def raster_file(path, n=N_LINES):
    rng = np.random.default_rng(1)
    out = ["G28", "G90", "M83", "M104 S215", "M140 S60", "M190 S60", "M109 S215", "G92 E0"]
    z, layer, x, y = 0.2, 0, 20.0, 20.0
    while len(out) < n:
        out += [";LAYER_CHANGE", f";Z:{z:.3f}", ";HEIGHT:0.2", f";LAYER:{layer}", f"M73 P{layer % 100} R{999 - layer}",
                "G1 E-0.8 F2400", f"G1 Z{z + 0.4:.3f} F600", f"G0 X{x:.3f} Y{y:.3f} F9000", f"G1 Z{z:.3f} F600",
                "G1 E0.8 F2400", ";TYPE:actuator", ";WIDTH:0.9"]
        first = True
        for row in range(int(rng.integers(80, 160))):
            x1 = 20.0 + float(rng.uniform(30, 60)) if row % 2 == 0 else 20.0
            out.append(f"G1 X{x1:.3f} E{abs(x1 - x) * 0.0372:.5f}" + (" F2500" if first else ""))
            first = False
            y += 0.9
            out.append(f"G1 Y{y:.3f} E{0.9 * 0.0372:.5f}")
            x = x1
        z, layer, y = round(z + 0.2, 3), layer + 1, 20.0
    path.write_text("\n".join(out[:n]) + "\n")


def sliced_file(path, n=N_LINES):
    rng = np.random.default_rng(2)
    out = ["M201 X1000 Y1000 Z200 E5000", "M203 X200 Y200 Z12 E120", "M204 P1000 R1000 T1250",
           "M205 X8.00 Y8.00 Z0.40 E1.50", "G28 ; home all", "G90", "M82", "M104 S215", "M109 S215", "G92 E0"]
    z, layer = 0.2, 0
    cx, cy = 110.0, 110.0
    while len(out) < n:
        out += [";LAYER_CHANGE", f";Z:{z:.2f}", ";HEIGHT:0.2", "G92 E0", f"G1 Z{z:.3f} F7800", "M106 S255"]
        e = 0.0
        for feature in ("Perimeter", "External perimeter", "Solid infill", "Internal infill"):
            out += [f";TYPE:{feature}", f";WIDTH:{rng.uniform(0.4, 0.5):.6f}", f"M204 P{rng.choice([800, 1000])}",
                    f"G1 F{rng.choice([1800, 2400, 3600])}"]
            a = float(rng.uniform(0, 2 * math.pi))
            r = float(rng.uniform(10, 80))
            for k in range(int(rng.integers(40, 120))):
                kind = rng.random()
                if kind < 0.3:  # an arc-fitted stretch
                    a2 = a + float(rng.uniform(0.2, 1.2))
                    x2, y2 = cx + r * math.cos(a2), cy + r * math.sin(a2)
                    i, j = cx - (cx + r * math.cos(a)), cy - (cy + r * math.sin(a))
                    e += r * (a2 - a) * 0.033
                    out.append(f"G3 X{x2:.3f} Y{y2:.3f} I{i:.3f} J{j:.3f} E{e:.5f}")
                    a = a2
                elif kind < 0.9:
                    a2 = a + float(rng.uniform(0.01, 0.1))
                    x2, y2 = cx + r * math.cos(a2), cy + r * math.sin(a2)
                    e += r * (a2 - a) * 0.033
                    out.append(f"G1 X{x2:.3f} Y{y2:.3f} E{e:.5f}")
                    a = a2
                elif kind < 0.95:
                    out.append(f"G1 E{e - 0.8:.5f} F2100")
                    out.append(f"G1 E{e:.5f}")
                else:
                    r = float(rng.uniform(10, 80))
                    out.append(f"G0 F9000 X{cx + r * math.cos(a):.3f} Y{cy + r * math.sin(a):.3f}")
        z, layer = round(z + 0.2, 3), layer + 1
    out.append("M107")
    path.write_text("\n".join(out[:n]) + "\n")


def cura_file(path, n=N_LINES):
    """Cura-like: CRLF, ;MESH/;TYPE comments, G0 with F first, inline comments, M106/M107 often, T0/T1."""
    rng = np.random.default_rng(5)
    out = [";FLAVOR:Marlin", ";Generated with Cura_SteamEngine 5.0", "M140 S60", "M105", "M190 S60", "M104 S200",
           "M105", "M109 S200", "M82 ;absolute extrusion mode", "G28 ;Home",
           "G1 Z15.0 F6000 ;Move the platform down 15mm", "G92 E0", "G1 F200 E3", "G92 E0", "M117 Printing...", "M107"]
    e, layer, z = 0.0, 0, 0.3
    while len(out) < n:
        out += [f";LAYER:{layer}", "M107" if layer == 0 else "M106 S255",
                f"G0 F6000 X{rng.uniform(50, 150):.3f} Y{rng.uniform(50, 150):.3f} Z{z:.2f}",
                ";TYPE:WALL-OUTER", f";MESH:part_{layer % 3}.stl"]
        if layer % 7 == 3:
            out += ["T1", "M104 T1 S205", "G92 E0", "T0"]
        x, y = 100.0, 100.0
        for k in range(int(rng.integers(200, 600))):
            r = rng.random()
            if r < 0.75:
                x, y = x + rng.uniform(-5, 5), y + rng.uniform(-5, 5)
                e += 0.05 * rng.uniform(0.5, 2)
                out.append(f"G1 X{x:.3f} Y{y:.3f} E{e:.5f}")
            elif r < 0.85:
                out.append(f"G0 X{x + rng.uniform(-20, 20):.3f} Y{y + rng.uniform(-20, 20):.3f}  ; travel")
            elif r < 0.9:
                out.append(f"G1 F{rng.choice([1500, 1800, 2700])} E{e - 6.5:.5f}")
                out.append(f"G1 F{rng.choice([1500, 1800, 2700])} E{e:.5f}")
            elif r < 0.95:
                out.append(";TYPE:" + rng.choice(["FILL", "SKIN", "WALL-INNER", "SUPPORT"]))
            else:
                out.append(f"M106 S{int(rng.integers(0, 256))}")
        layer, z = layer + 1, round(z + 0.2, 2)
        out.append(f";TIME_ELAPSED:{layer * 37.5:.6f}")
    out += ["M140 S0", "M107", "G91", "G1 E-2 F2700", "G1 E-2 Z0.2 F2400", "G1 X5 Y5 F3000", "G1 Z10", "G90", "M84",
            "M82", "M104 S0"]
    path.write_bytes(("\r\n".join(out[:n]) + "\r\n").encode())

def relative_file(path, n=N_LINES):
    rng = np.random.default_rng(7)
    out = ["G28", "G21", "G91", "M83", "G1 Z5 F600"]
    while len(out) < n:
        r = rng.random()
        if r < 0.6:
            out.append(f"G1 X{rng.uniform(-3, 3):.4f} Y{rng.uniform(-3, 3):.4f} E{rng.uniform(0, 0.2):.5f}")
        elif r < 0.7:
            out.append(f"G2 X{rng.uniform(-3, 3):.3f} Y{rng.uniform(-3, 3):.3f} R{rng.uniform(3, 8):.3f} E0.1")
        elif r < 0.75:
            out.append(f"G3 X{rng.uniform(-3, 3):.3f} Y{rng.uniform(-3, 3):.3f} I{rng.uniform(-3, 3):.3f} "
                       f"J{rng.uniform(-3, 3):.3f}")
        elif r < 0.8:
            out.append(f"G0 X{rng.uniform(-10, 10):.2f} Y{rng.uniform(-10, 10):.2f} F{rng.choice([3000, 6000, 9000])}")
        elif r < 0.83:
            out.append("G92 X0 Y0 E0")
        elif r < 0.85:
            out.append(f"G4 P{int(rng.integers(0, 50))}")
        elif r < 0.9:
            out.append(f"G1 Z{rng.uniform(-0.2, 0.2):.3f}")
        elif r < 0.93:
            out.append(f"M204 S{rng.choice([500, 1000, 1500])}")
        elif r < 0.96:
            out += ["G90", f"G1 X{rng.uniform(50, 200):.2f} Y{rng.uniform(50, 200):.2f}", "G91"]
        else:
            out.append(f"M220 S{rng.choice([80, 100, 120])}")
    path.write_text("\n".join(out[:n]) + "\n")


def commands_file(path, n=N_LINES):
    rng = np.random.default_rng(9)
    out = ["G28", "G90", "M82", "G92 E0"]
    e, k = 0.0, 1
    while len(out) < n:
        r = rng.random()
        if r < 0.35:
            e += 0.03
            out.append(f"G1 X{rng.uniform(10, 200):.3f} Y{rng.uniform(10, 200):.3f} E{e:.5f} "
                       f"F{rng.choice([1200, 3000])}")
        elif r < 0.45:
            out.append(f"M117 Layer {k} of many; 50%")
        elif r < 0.55:
            out.append(f"M73 P{k % 100} R{1000 - k % 1000}")
        elif r < 0.65:
            out.append("; " + "x" * int(rng.integers(5, 60)))
        elif r < 0.7:
            out.append("")
        elif r < 0.75:
            out.append(f"N{k} G1 X{rng.uniform(10, 200):.2f} Y{rng.uniform(10, 200):.2f}*{int(rng.integers(0, 255))}")
        elif r < 0.8:
            out.append("M105")
        elif r < 0.85:
            out.append(f"M106 S{int(rng.integers(0, 256))}")
        elif r < 0.9:
            out.append(f"G1 X{rng.uniform(10, 200):.3f} Y{rng.uniform(10, 200):.3f} ; comment after move")
        elif r < 0.93:
            out.append(f"M104 S{int(rng.integers(190, 220))}")
        elif r < 0.96:
            out.append(f"G1 x{rng.uniform(10, 200):.3f} y{rng.uniform(10, 200):.3f}")
        else:
            out.append(f"X{rng.uniform(10, 200):.3f} Y{rng.uniform(10, 200):.3f}")
        k += 1
    path.write_text("\n".join(out[:n]) + "\n")


def pattern_file(path):
    """Our own output: the built-in leaf's pattern.gcode, designed here."""
    import shutil
    import sys
    out = path.parent / "leaf"
    subprocess.run([sys.executable, "-m", "fourdmesh", "design", "sample:leaf", "-o", str(out)], check=True,
                   capture_output=True)
    shutil.copy(out / "pattern.gcode", path)


def split_loop(path) -> int:
    words = 0
    with open(path) as fh:
        for line in fh:
            words += len(line.split())
    return words


def best_of(n, fn):
    best, out = math.inf, None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


KINDS = {"pattern": pattern_file, "raster": raster_file, "sliced": sliced_file, "cura": cura_file,
         "relative": relative_file, "commands": commands_file}


@pytest.mark.parametrize("kind", list(KINDS))
def test_bench_estimate_against_a_split_loop(tmp_path, kind):
    profile = load_profile("stacker_s4")
    path = tmp_path / f"{kind}.gcode"
    KINDS[kind](path)
    # Interleaved, best of several: the machine is shared, and the load hits numpy's memory
    # traffic harder than the reference's short loop, so take many.
    t_ref = t_est = math.inf
    est = None
    for _ in range(8):
        t, _ = best_of(1, lambda: split_loop(path))
        t_ref = min(t_ref, t)
        t, est = best_of(1, lambda: estimate_file(path, profile))
        t_est = min(t_est, t)
    ratio = t_est / t_ref
    load = os.getloadavg()[0]
    print(f"\n{kind}: {est.lines} lines, {path.stat().st_size / 1e6:.1f} MB; estimate {t_est:.3f} s, split loop "
          f"{t_ref:.3f} s: ratio {ratio:.2f} (target <= 3), load {load:.1f}; print time {est.time_s / 3600:.2f} h, "
          f"{est.moves} moves, {est.layers} layers")
    assert est.moves > 0.3 * est.lines
    assert ratio <= 3.0


KLIPPER_CFG = """
[mcu]
serial: /tmp/klipper_host_mcu
[printer]
kinematics: cartesian
max_velocity: 250
max_accel: 1200
max_z_velocity: 10
max_z_accel: 100
square_corner_velocity: {scv:.4f}
minimum_cruise_ratio: 0.0
[force_move]
enable_force_move: True
[stepper_x]
step_pin: gpio0
dir_pin: gpio1
enable_pin: gpio2
microsteps: 16
rotation_distance: 40
endstop_pin: gpio3
position_endstop: 0
position_max: 520
[stepper_y]
step_pin: gpio4
dir_pin: gpio5
enable_pin: gpio6
microsteps: 16
rotation_distance: 40
endstop_pin: gpio7
position_endstop: 0
position_max: 320
[stepper_z]
step_pin: gpio8
dir_pin: gpio9
enable_pin: gpio10
microsteps: 16
rotation_distance: 8
endstop_pin: gpio11
position_endstop: 0
position_max: 400
[extruder]
step_pin: gpio12
dir_pin: gpio13
enable_pin: gpio14
microsteps: 16
rotation_distance: 33.5
nozzle_diameter: 0.800
filament_diameter: 1.750
max_extrude_cross_section: 50
max_extrude_only_velocity: 40
max_extrude_only_accel: 5000
heater_pin: gpio15
sensor_type: EPCOS 100K B57560G104F
sensor_pin: analog0
control: watermark
min_temp: 0
max_temp: 300
min_extrude_temp: 0
"""


def _klipper_s(klipper, python, cfg, lines, tmp_path, name) -> float:
    path, log = tmp_path / f"{name}.gcode", tmp_path / f"{name}.log"
    path.write_text("\n".join(lines) + "\n")
    # Batch-mode klippy here (cffi 2) at times aborts in its C helper, mostly while tearing
    # down after it logged the time: the time is read from the log, and a run without it retried.
    for _ in range(4):
        log.unlink(missing_ok=True)
        done = subprocess.run([python, "klippy/klippy.py", str(cfg), "-i", str(path), "-o", "/dev/null",
                               "-d", "out/klipper.dict", "-l", str(log)], cwd=klipper, capture_output=True,
                              text=True, timeout=3000)
        found = re.findall(r"Exiting \(print time ([0-9.]+)s\)", log.read_text() if log.exists() else "")
        if found:
            return float(found[-1])
    raise AssertionError(f"klippy gave no print time: {done.stderr[-500:]}")


@pytest.mark.skipif(not os.environ.get("FOURDMESH_KLIPPER"), reason="needs a Klipper checkout (FOURDMESH_KLIPPER)")
def test_bench_estimate_agrees_with_klippers_planner(tmp_path):
    klipper = os.environ["FOURDMESH_KLIPPER"]
    python = os.environ.get("FOURDMESH_KLIPPER_PYTHON", "python3")
    base = load_profile("stacker_s4")
    accel, jd = 1200.0, base.motion.junction_deviation_mm
    profile = base.model_copy(update={"motion": base.motion.model_copy(
        update={"print_accel_mm_s2": accel, "travel_accel_mm_s2": accel})})
    cfg = tmp_path / "printer.cfg"
    cfg.write_text(KLIPPER_CFG.format(scv=math.sqrt(jd * accel / (math.sqrt(2) - 1))))  # Klipper's jd formula
    head = ["SET_KINEMATIC_POSITION X=0 Y=0 Z=0", "G90", "M83"]

    def moves_only(line):  # Klipper and Marlin differ on M204 P/T and heating: moves alone
        text = line.split(";")[0].strip()
        return not text or text.startswith(("G0", "G1", "G4", "G92")) or text in ("G90", "G91", "M82", "M83")

    raster_file(tmp_path / "r.gcode", 20_000)
    sliced_file(tmp_path / "s.gcode", 20_000)
    rng = np.random.default_rng(3)
    cases = {
        "raster": [l for l in (tmp_path / "r.gcode").read_text().splitlines() if moves_only(l)],
        "sliced, arcs left out": ["M82"] + [l for l in (tmp_path / "s.gcode").read_text().splitlines()
                                            if moves_only(l) and not l.startswith(("G2", "G3"))],
        "random travels": [f"G1 X{rng.uniform(10, 500):.3f} Y{rng.uniform(10, 300):.3f} "
                           f"F{rng.choice([3000, 9000, 15000])}" for _ in range(3000)],
        "circle, 2 mm chords": [f"G1 X{260 + 100 * math.cos(k * 0.02):.3f} Y{160 + 100 * math.sin(k * 0.02):.3f} "
                                f"E0.06 F4800" for k in range(6000)],
    }
    start = _klipper_s(klipper, python, cfg, head + ["G4 P0"], tmp_path, "base")
    for name, body in cases.items():
        ours = estimate_lines(head + body, profile).time_s
        theirs = _klipper_s(klipper, python, cfg, head + body, tmp_path, name.split()[0]) - start
        print(f"\n{name}: {len(body)} lines; ours {ours:.1f} s, Klipper {theirs:.1f} s, ours / Klipper {ours / theirs:.4f}")
        assert ours == pytest.approx(theirs, rel=0.02)


@pytest.mark.parametrize("kind", list(KINDS))
def test_bench_the_estimate_verb_against_a_split_loop(tmp_path, kind, capsys):
    """The whole ``fourdmesh estimate FILE`` in-process -- the estimate and the pre-send safety
    scan ``print`` would run (issue 14: the verb on any file within 3x the split loop)."""
    import contextlib
    import io

    from fourdmesh.cli import main

    path = tmp_path / f"{kind}.gcode"
    KINDS[kind](path)

    def verb():
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(["estimate", str(path)])
        return code, out.getvalue(), err.getvalue()

    t_ref = t_verb = cpu_ref = cpu_verb = math.inf
    for _ in range(8):
        c0 = time.process_time()
        t, _ = best_of(1, lambda: split_loop(path))
        c1 = time.process_time()
        t_ref, cpu_ref = min(t_ref, t), min(cpu_ref, c1 - c0)
        t, (code, out, err) = best_of(1, verb)
        t_verb, cpu_verb = min(t_verb, t), min(cpu_verb, time.process_time() - c1)
    ratio = t_verb / t_ref
    load = os.getloadavg()[0]
    warned = err.count("warning:")
    # The CPU-time ratio beside it: the machine is shared, and the wall clock counts others' turns.
    print(f"\n{kind}: {path.stat().st_size / 1e6:.1f} MB; estimate verb {t_verb:.3f} s, split loop {t_ref:.3f} s: "
          f"ratio {ratio:.2f} (target <= 3; CPU time {cpu_verb / cpu_ref:.2f}), load {load:.1f}; {warned} safety warnings")
    assert code in (0, None) and "time:" in out and "moves:" in out
    assert ratio <= 3.0
