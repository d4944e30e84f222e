"""The estimator's commands inside the arrays: stops as pad blocks in the planner, modal
commands inside Machine.program, heater clocks, the tokeniser's skipped codes -- each held to
the one-at-a-time way of doing the same thing (flush() and dwell(), Machine.move/apply, a
chunk per line)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from fourdmesh.fabrication import tokens
from fourdmesh.fabrication.estimate import estimate_lines
from fourdmesh.fabrication.machine import Machine
from fourdmesh.fabrication.tokens import COLUMNS, read_program
from fourdmesh.fabrication.planner import MotionLimits, Planner
from fourdmesh.profile import load_profile


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def jerk_profile(profile):
    jerk = profile.motion.max_feedrate_mm_s.model_copy(update={"x": 10, "y": 10, "z": 0.4, "e": 5})
    return profile.model_copy(update={"motion": profile.motion.model_copy(
        update={"junction_deviation_mm": None, "jerk_mm_s": jerk})})


def moves(rng, n):
    dx = rng.choice([0.0, 1.0, -1.0], n) * rng.uniform(0.05, 30, n)
    dy = rng.choice([0.0, 1.0, -1.0], n) * rng.uniform(0.05, 30, n)
    dz = np.where(rng.random(n) < 0.05, rng.uniform(-0.5, 0.5, n), 0.0)
    de = np.where(rng.random(n) < 0.7, rng.uniform(0, 0.5, n), np.where(rng.random(n) < 0.5, -0.8, 0.0))
    feed = rng.choice([20.0, 40.0, 150.0, 300.0], n)
    return dx, dy, dz, de, feed


@pytest.mark.parametrize("jerk", [False, True])
@pytest.mark.parametrize("seed,window", [(0, 16), (1, 4), (2, 1), (3, 32)])
def test_stops_inside_the_arrays_equal_flush_and_dwell_bit_for_bit(profile, seed, window, jerk):
    prof = jerk_profile(profile) if jerk else profile
    rng = np.random.default_rng(seed)
    n = 1500
    cols = moves(rng, n)
    stop_p = sorted(rng.integers(0, n + 1, 25).tolist() + [0, n, 7, 7])
    stops = [(p, float(rng.choice([0.0, 0.05, 1.5]))) for p in stop_p]
    # Clocks (what M104 sees) and marks, each after some stops.
    probes = sorted((int(p), int(np.searchsorted(stop_p, p, side=s)))
                    for p, s in zip(rng.integers(0, n + 1, 30), rng.choice(["left", "right"], 30)))
    # One at a time: add up to the point, read time_s there, flush and dwell at a stop.
    one = Planner(MotionLimits.from_profile(prof), window)
    expect = {}
    left = {p: int(np.searchsorted(stop_p, p)) for p, _ in probes}
    events = sorted([(p, 1, j) for j, (p, _) in enumerate(stops)] +
                    [(p, 0 if k == left[p] else 2, j) for j, (p, k) in enumerate(probes)])
    done = 0
    for p, kind, j in events:
        one.add(*(c[done:p] for c in cols))
        done = p
        if kind == 1:
            one.dwell(stops[j][1])
        else:
            expect[j] = one.time_s  # runs all but the newest `window` blocks, as the firmware
            one.mark(10_000 + j)
    one.add(*(c[done:] for c in cols))
    one.flush()
    # The same in two calls (a stop list in each), each probe at (moves before, stops before).
    batch = Planner(MotionLimits.from_profile(prof), window)
    cut = int(rng.integers(1, n))
    split = sum(1 for p in stop_p if p < cut)
    for lo, hi, k0 in ((0, cut, 0), (cut, n, split)):
        mine = [(p - lo, d) for p, d in stops if (lo <= p < hi) or (hi == n and p == n)]
        clocks = [(j, p - lo, k - k0) for j, (p, k) in enumerate(probes)
                  if (p < cut or (p == cut and k <= split)) == (lo == 0)]
        batch.add(*(c[lo:hi] for c in cols), marks=[(10_000 + j, p, k) for j, p, k in clocks],
                  stops=mine, clocks=clocks)
    batch.flush()
    assert batch.time_s == one.time_s and batch.time_s > 0
    assert batch.clock_times == expect
    assert sorted(batch.checkpoints) == sorted(one.checkpoints)


def program_inputs(steps) -> tuple[np.ndarray, list]:
    """``Machine.program``'s arguments for ``(code, words)`` steps: the G1 words as rows, the
    other commands as ``(moves before it, code, words)`` events."""
    words = np.array([[p.get(c, math.nan) for c in COLUMNS] for code, p in steps if code == "G1"])
    events, k = [], 0
    for code, p in steps:
        if code == "G1":
            k += 1
        else:
            events.append((k, code, p))
    return words.reshape(-1, len(COLUMNS)), events


def moves_one_by_one(machine, steps):
    """Follow ``steps`` with ``Machine.apply`` / ``Machine.move``: ``(k, delta)`` after the k-th move,
    the machine then standing where that move left it (the reference for ``Machine.program``)."""
    k = 0
    for code, p in steps:
        if code != "G1":
            machine.apply(code, p)
            continue
        yield k, machine.move(p)
        k += 1


def random_program(rng: random.Random, n: int) -> list:
    steps = []
    for _ in range(n):
        r = rng.random()
        if r < 0.2:
            code = rng.choice(["G90", "G91", "M82", "M83", "G20", "G21", "G92", "G28"])
            params = {}
            if code == "G92":
                params = {a: round(rng.uniform(-5, 5), 2) for a in rng.sample("XYZE", rng.randint(1, 3))}
            elif code == "G28":
                params = {a: math.nan for a in rng.sample("XYZ", rng.randint(0, 2))}
            steps.append((code, params))
        else:
            steps.append(("G1", {a: round(rng.uniform(-50, 50), 3) for a in rng.sample("XYZEF", rng.randint(0, 4))}))
    return steps


@pytest.mark.parametrize("known", [True, False])
def test_machine_program_follows_the_commands_as_move_and_apply_do(known):
    rng = random.Random(4 + known)
    for _ in range(150):
        steps = random_program(rng, rng.randint(0, 40))
        one, many = Machine(known=known), Machine(known=known)
        run = many.program(*program_inputs(steps))
        for k, delta in moves_one_by_one(one, steps):
            for axis, d in zip("XYZE", delta):
                assert run.delta[axis][k] == pytest.approx(d, abs=1e-9)
                assert run.after[axis][k] == pytest.approx(one.pos[axis], abs=1e-9)
                if axis != "E":
                    assert run.known[axis][k] == one.known[axis]
            assert (one.feed_mm_min is None and math.isnan(run.feed[k])) or run.feed[k] == one.feed_mm_min
        assert many.pos == pytest.approx(one.pos, abs=1e-9) and many.offset == pytest.approx(one.offset, abs=1e-9)
        assert (many.known, many.absolute, many.absolute_e, many.scale) == \
            (one.known, one.absolute, one.absolute_e, one.scale)


def mixed_lines(rng: random.Random, n: int) -> list[str]:
    """Moves among every command the estimator follows, and some it does not."""
    out = ["G28", "G90", "M82", "M104 S200", "M140 S60"]
    e = 0.0
    for i in range(n):
        r = rng.random()
        if r < 0.55:
            e += rng.uniform(0, 0.3)
            out.append(f"G1 X{rng.uniform(10, 200):.3f} Y{rng.uniform(10, 200):.3f} E{e:.5f}"
                       + (f" F{rng.choice([1200, 3000, 9000])}" if rng.random() < 0.3 else ""))
        else:
            out.append(rng.choice([
                "G91", "G90", "M83", "M82", "G92 E0", "G92 X10 Y10", "G28 X", "G4 P20", "G4 S0.5", "M400",
                f"M104 S{rng.randint(190, 230)}", f"M109 S{rng.randint(190, 230)}", "M140 S65", "M190 S60",
                f"M204 P{rng.choice([500, 900])} T1500", "M204 S700", f"M220 S{rng.choice([80, 100, 125])}",
                "M205 X8 Y8", "M205 J0.02", "M201 X800 Y800", "M203 X150", "G20", "G21", ";LAYER_CHANGE",
                f"G2 X{rng.uniform(10, 100):.2f} Y{rng.uniform(10, 100):.2f} I5 J0 E{e:.3f}",
                f"G3 X{rng.uniform(-2, 2):.2f} Y1 R4", "M106 S128", "M117 hi X99", "M73 P5", "T0",
                f"N{i} G1 X{rng.uniform(10, 50):.1f}*12", f"g1 x{rng.uniform(10, 50):.2f}",
                f"X{rng.uniform(10, 50):.2f}",
                f"G1 Z{rng.uniform(0.2, 5):.2f} ; hop", "G1 E-0.8 F2400", "", "; text"]))
    return out


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("jerk", [False, True])
def test_a_chunk_per_line_gives_what_whole_chunks_give(profile, monkeypatch, seed, jerk):
    """A one-line chunk is every command on its own (the planner stops, the machine's modes
    and the heaters read one at a time): whole chunks must give the same figures."""
    prof = jerk_profile(profile) if jerk else profile
    lines = mixed_lines(random.Random(seed), 500)
    whole = estimate_lines(lines, prof, checkpoint_every=37)
    monkeypatch.setattr(tokens, "CHUNK_LINES", 1)
    single = estimate_lines(lines, prof, checkpoint_every=37)
    for name in ("time_s", "filament_mm", "travel_mm", "extrude_mm", "heat_up_s", "dwell_s"):
        assert getattr(whole, name) == pytest.approx(getattr(single, name), rel=1e-12), name
    assert (whole.moves, whole.layers, whole.heat_waits, whole.lines) == \
        (single.moves, single.layers, single.heat_waits, single.lines)
    assert [c[0] for c in whole.checkpoints] == [c[0] for c in single.checkpoints]
    assert [c[1] for c in whole.checkpoints] == pytest.approx([c[1] for c in single.checkpoints], rel=1e-12)
    assert whole.heat_up_s > 0 and whole.dwell_s > 0 and whole.heat_waits > 3


def test_the_tokeniser_leaves_unwanted_codes_unparsed():
    lines = ["M117 Hello X9", "M106 S255", "G92 E0", "M204 P800", "G1 X5", "T1", "M73 P1 R2", "g1 x2", "N3 M105*4",
             "M862.3 P \"MK3\"", "; c"]
    (all_,) = read_program(lines)
    (some,) = read_program(lines, frozenset({"G92", "M204", "G1"}))
    assert some.code.tolist() == [-4, -4, -1, -1, 1, -4, -4, 1, -1, -1, -2]  # "g1 x2": a plain move
    assert [c for c in all_.commands if c[0] in (2, 3, 8, 9)] == some.commands
    assert all_.code[some.code != -4].tolist() == some.code[some.code != -4].tolist()


def test_the_number_matrix_reads_every_length_as_float_does():
    """Words of 1 to 17 characters, signs, points, and malformed ones, mixed in one chunk (so
    one matrix holds short and long words): the plain moves' numbers are float()'s exactly,
    and whatever the matrix refuses the parser reads."""
    rng = random.Random(8)
    lines, expect = [], []
    for _ in range(4000):
        words = {}
        for axis in rng.sample("XYZEF", rng.randint(1, 4)):
            a, b = rng.randint(0, 9), rng.choice([None, 0, 1, 3, 5, 8])
            text = ("-" if rng.random() < 0.3 else "") + "".join(rng.choice("0123456789") for _ in range(a))
            text += "" if b is None else "." + "".join(rng.choice("0123456789") for _ in range(b))
            if rng.random() < 0.03:
                text = rng.choice(["1..2", "--1", "1-", "-", ".", "1e3", "0x1", "+1"])
            words[axis] = text
        lines.append(f"G{rng.randint(0, 3)} " + " ".join(f"{k}{v}" for k, v in words.items()))
        expect.append(words)
    (chunk,) = read_program(lines)
    assert (chunk.code >= 0).sum() > 3000
    for i, line in enumerate(lines):
        if chunk.code[i] < 0:
            assert (i, tokens.parse_line(line)) in chunk.commands
            continue
        got = {c: v for c, v in zip(COLUMNS, chunk.words[i].tolist()) if not math.isnan(v)}
        want = {k: float(v) for k, v in expect[i].items()}
        assert got == want and all(math.copysign(1, got[k]) == math.copysign(1, want[k]) for k in got), line


@pytest.mark.parametrize("jerk", [False, True])
def test_the_short_backward_pass_changes_no_bit(profile, monkeypatch, jerk):
    """Chains that meet no junction cap near their block (a fine polygon, long straight runs)
    are run over the whole window: any first depth gives the same times."""
    from fourdmesh.fabrication import planner as planner_module

    prof = jerk_profile(profile) if jerk else profile
    k = np.arange(3000)
    x, y = 100 * np.cos(k * 0.01), 100 * np.sin(k * 0.01)
    dx, dy = np.diff(x, prepend=0.0), np.diff(y, prepend=0.0)
    dx[1000:1400], dy[1000:1400] = 0.5, 0.0  # a straight run of short moves, then a stop
    rng = np.random.default_rng(3)
    dx[2000:2300], dy[2000:2300] = rng.uniform(-2, 2, 300), rng.uniform(-2, 2, 300)
    cols = (dx, dy, np.zeros(3000), np.full(3000, 0.05), rng.choice([30.0, 80.0, 250.0], 3000))
    times = []
    for near in (1, 4, 16, 64):
        monkeypatch.setattr(planner_module, "_NEAR", near)
        planner = Planner(MotionLimits.from_profile(prof), 16)
        planner.add(*cols, marks=[(i, p) for i, p in enumerate(range(0, 3000, 97))], stops=[(1400, 0.0)])
        planner.flush()
        times.append((planner.time_s, planner.checkpoints))
    assert all(t == times[0] for t in times[1:]) and times[0][0] > 0
