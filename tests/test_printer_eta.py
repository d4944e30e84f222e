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


def _run_pace(rate_at, *, rebase_at=None, total_lines=100_000, dt=0.2, eta=None):
    """Feed a WallPace samples of a job whose lines go at ``rate_at(fraction)`` lines per
    streamed second; [(fraction, ETA, real remaining)] with the real remaining computed after."""
    from fourdmesh.printer.eta import WallPace

    pace, t, line, out = WallPace(), 0.0, 0, []
    while line < total_lines:
        f = line / total_lines
        if rebase_at is not None and f >= rebase_at:
            pace.rebase()
            rebase_at = None
        wall, _ = pace.sample(eta, line, f, t)
        out.append((f, wall, t))
        line = min(total_lines, line + int(rate_at(f) * dt))
        t += dt
    return [(f, wall, t - at) for f, wall, at in out]


def test_wall_pace_measures_from_the_end_of_the_start_up_work():
    # The first 15 % go at half speed (the host counted and estimated the file meanwhile); then
    # the job says so: from 25 % on the ETA is the pace of the rest, not of the start.
    samples = _run_pace(lambda f: 2500 if f < 0.15 else 5000, rebase_at=0.15)
    late = [(f, eta, real) for f, eta, real in samples if f >= 0.25 and real >= 2]
    assert late and max(abs(eta - real) / real for f, eta, real in late) < 0.05
    # Without the word from the host the slow start weighs on the ETA much longer.
    stale = _run_pace(lambda f: 2500 if f < 0.15 else 5000)
    at_25 = next(eta / real for f, eta, real in stale if f >= 0.25)
    assert at_25 > 1.15


def test_wall_pace_ignores_a_rebase_before_its_origin_and_follows_a_change_of_pace():
    # Told at once (a small file: the estimate was ready before the first 1 %): nothing moves.
    samples = _run_pace(lambda f: 4000, rebase_at=0.0)
    assert max(abs(eta - real) / real for f, eta, real in samples if f >= 0.10 and real >= 2) < 0.03
    # The machine gets busier at 50 %: within a stretch the ETA moves most of the way.
    samples = _run_pace(lambda f: 5000 if f < 0.5 else 3000)
    err = [(f, abs(eta - real) / real) for f, eta, real in samples if real >= 2 and f >= 0.10]
    assert max(e for f, e in err if f >= 0.65) < 0.20
    # A stretch of one second at a third of the speed moves the ETA by at most half of it.
    samples = _run_pace(lambda f: 1500 if 0.40 <= f < 0.41 else 4500)
    assert max(abs(eta - real) / real for f, eta, real in samples if f >= 0.10 and real >= 2) < 0.20


def test_wall_pace_takes_the_slower_of_bytes_and_the_estimators_time():
    # The second half has twice the estimated seconds per line: a printer bound by its motion
    # slows there, and the ETA (time measure) says so before the bytes could.
    eta = CheckpointEta([(0, 0.0), (50_000, 100.0), (100_000, 300.0)], 300.0)
    samples = _run_pace(lambda f: 5000 if f < 0.5 else 2500, eta=eta)
    at_30 = next((eta_s, real) for f, eta_s, real in samples if f >= 0.30)
    assert abs(at_30[0] - at_30[1]) / at_30[1] < 0.10
