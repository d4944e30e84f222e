"""The ETA of a print on the demo's simulated printer follows the wall clock (issue 16 part 3).

The demo's printer runs its clock 500 times faster than the wall's and is bound by the serial
exchange, so the estimator's hours are not what the user waits. After the first 10 % of the
print the ETA the job screen shows must be within 20 % of the real remaining time; the
simulated clock is shown beside it, labelled."""

from __future__ import annotations

import random
import time

import pytest

from fourdmesh import demo
from fourdmesh.printer.eta import CheckpointEta, pace_remaining
from fourdmesh.printer.session import open_print
from fourdmesh.tui.job_app import times_text


def demo_like_job(path, layers: int = 24, per_layer: int = 500, seed: int = 4):
    """Heat and wait, then layers of short extrusions (a pattern's shape, a test's size)."""
    rnd = random.Random(seed)
    out = ["M140 S60", "M104 S200", "G28", "G90", "M82", "G92 E0", "M190 S60", "M109 S200"]
    x, y, e = 200.0, 150.0, 0.0
    for layer in range(layers):
        out += [";LAYER_CHANGE", f";LAYER:{layer}", f"G1 Z{0.2 * (layer + 1):.2f} F600"]
        for _ in range(per_layer):
            x = min(400.0, max(50.0, x + rnd.uniform(-4, 4)))
            y = min(300.0, max(20.0, y + rnd.uniform(-4, 4)))
            e += 0.2
            out.append(f"G1 X{x:.2f} Y{y:.2f} E{e:.3f} F{rnd.choice((1800, 2400))}")
    out += ["M104 S0", "M140 S0", "G28 X"]
    path.write_text("\n".join(out) + "\n")
    return path


def eta_errors(tmp_path, gcode, time_scale: float, min_left_s: float = 1.5) -> tuple[list, list, float]:
    """Print ``gcode`` on the demo's simulated printer; (progress events, checked samples, seconds).

    Samples are those after the first 10 % with at least ``min_left_s`` still to go (the
    screen shows whole seconds: a second is already 20 % of five)."""
    session = open_print(gcode, port="fake", profile=demo.DEMO_PROFILE, journal=str(tmp_path / "j.json"),
                         fake_args=demo.fake_printer_args(time_scale))
    seen = []
    session.job.subscribe(lambda e: seen.append(e) if e.kind == "progress" else None)
    try:
        t0 = time.monotonic()
        assert session.job.run().value == "done"
        took = time.monotonic() - t0
    finally:
        session.close()
    end = seen[-1].elapsed_s
    checked = []
    for e in seen:
        real_left = end - e.elapsed_s
        if e.fraction >= 0.10 and real_left >= min_left_s and e.eta_s is not None:
            checked.append((e.fraction, e.eta_s, real_left))
    return seen, checked, took


def report(what: str, checked: list, took: float) -> float:
    errors = [(abs(eta - real) / real, f, eta, real) for f, eta, real in checked]
    worst = max(errors)
    print(f"\nETA, {what}: {len(checked)} samples after the first 10 % of a {took:.1f} s print; "
          f"worst error {100 * worst[0]:.1f} % of the real remaining time (at {100 * worst[1]:.0f} %: "
          f"shown {worst[2]:.1f} s, real {worst[3]:.1f} s)")
    for i in range(0, len(checked), max(1, len(checked) // 8)):
        f, eta, real = checked[i]
        print(f"  at {100 * f:4.0f} %: ETA {eta:6.1f} s, real {real:6.1f} s")
    return worst[0]


def test_the_eta_of_a_simulated_print_follows_the_simulated_clock(tmp_path):
    # A simulated clock 50 times faster than the wall's and a print bound by its motion: the
    # estimator's hours become the wall's minutes, whatever the machine's load.
    gcode = demo_like_job(tmp_path / "demo.gcode", layers=6)
    seen, checked, took = eta_errors(tmp_path, gcode, 0.02)
    assert len(checked) >= 10, f"too few samples in a {took:.1f} s print"
    assert report("motion-bound simulated printer (time scale 0.02)", checked, took) <= 0.20
    # The simulated clock is there too, labelled, and far larger than the wall clock's.
    mid = next(e for e in seen if e.fraction >= 0.5)
    assert mid.eta_printer_s is not None and mid.eta_printer_s > 20 * mid.eta_s
    text = times_text(mid.elapsed_s, mid.eta_s, mid.eta_printer_s, simulated=True)
    assert "remaining" in text and "simulated clock" in text


def test_pace_and_checkpoints():
    eta = CheckpointEta([(0, 0.0), (100, 50.0), (200, 150.0), (300, 200.0)], 200.0)
    wall, printer = eta.remaining(150, 0.2, 0.5)
    assert wall == printer == pytest.approx(100.0)           # no pace yet: the estimate
    wall, printer = eta.remaining(150, 30.0, 0.5)
    assert printer == pytest.approx(100.0) and wall == pytest.approx(30.0)   # link-bound: bytes
    assert pace_remaining(10.0, 0.25) == pytest.approx(30.0)
    assert pace_remaining(0.3, 0.25) is None                 # too early to have a pace
    assert pace_remaining(5.0, 0.005) is None                # too little done to have a pace
