"""``estimate FILE`` against a plain Python loop that splits every line of the same file.

    python3 -m pytest -m bench -s -q tests/bench/test_bench_estimate.py

Issue 14's figure: the estimate of any file within 3x the reference, measured in the same run
(the machine is shared and noisy), on two inputs written here:

* ``raster``: 300k lines as fourdmesh writes them -- short serpentine rows, links, retracts,
  Z hops, layer comments and M73 progress;
* ``sliced``: 300k lines as a slicer with arc fitting writes them (PrusaSlicer-like):
  ``;TYPE:``/``;WIDTH:`` comments, G2/G3 with I/J, moves with F first or last, ``G1 F`` alone,
  M204 per feature, M106 fan and ``G92 E0`` with absolute E every layer.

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


@pytest.mark.parametrize("kind", ["raster", "sliced"])
def test_bench_estimate_against_a_split_loop(tmp_path, kind):
    profile = load_profile("stacker_s4")
    path = tmp_path / f"{kind}.gcode"
    (raster_file if kind == "raster" else sliced_file)(path)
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
    print(f"\n{kind}: {N_LINES} lines, {path.stat().st_size / 1e6:.1f} MB; estimate {t_est:.3f} s, split loop "
          f"{t_ref:.3f} s: ratio {ratio:.2f} (target <= 3); print time {est.time_s / 3600:.2f} h, "
          f"{est.moves} moves, {est.layers} layers")
    assert est.moves > 0.8 * N_LINES * (0.9 if kind == "raster" else 0.7)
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
