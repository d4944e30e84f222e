"""The planner (arrays, in batches) against a one-move-at-a-time reference: the same numbers.

The reference is the estimator's former scalar planner, kept here as the test's oracle: a
plain transcription of Marlin's planner loop, independent of the numpy one.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from fourdmesh.fabrication.estimate import estimate_lines
from fourdmesh.fabrication.planner import MotionLimits, Planner
from fourdmesh.fabrication.planner import trapezoid_time_s as planner_trapezoid_s
from fourdmesh.profile import load_profile


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def raster_moves(rng, n):
    """Serpentine rows with links, retracts, travels, tiny and zero moves, feed changes."""
    kinds = rng.choice(["row", "link", "retract", "travel", "tiny", "zero", "z", "arc"], n,
                       p=[0.4, 0.25, 0.05, 0.08, 0.07, 0.03, 0.02, 0.1])
    dx, dy, dz, de = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    row = rng.uniform(0.2, 30, n) * rng.choice([-1, 1], n)
    dx[kinds == "row"] = row[kinds == "row"]
    dy[kinds == "link"] = 0.9
    travel = kinds == "travel"
    dx[travel], dy[travel] = rng.uniform(-80, 80, travel.sum()), rng.uniform(-80, 80, travel.sum())
    tiny = kinds == "tiny"
    dx[tiny] = rng.choice([1e-10, 1e-4, 0.004], tiny.sum())
    dz[kinds == "z"] = rng.choice([0.2, 0.4, -0.4], (kinds == "z").sum())
    arc = kinds == "arc"  # short segments turning gently: the small-segment arc limit
    ang = np.cumsum(rng.uniform(0.05, 0.6, n))
    dx[arc], dy[arc] = 0.5 * np.cos(ang[arc]), 0.5 * np.sin(ang[arc])
    printing = np.isin(kinds, ["row", "link", "tiny", "arc"])
    de[printing] = np.hypot(dx, dy)[printing] * 0.0372
    de[kinds == "retract"] = rng.choice([-1.5, 1.5], (kinds == "retract").sum())
    feed = np.where(printing, rng.choice([2500, 5000, 20000], n), 9000) / 60.0
    return dx, dy, dz, de, feed



_MIN_PLANNER_SPEED = 0.05


class _Block:
    __slots__ = ("length", "accel", "v_nom", "v_junction", "v_back", "unit")

    def __init__(self, length, accel, v_nom, unit):
        self.length = length
        self.accel = accel
        self.v_nom = v_nom
        self.unit = unit  # (ux, uy, uz, ue) over the move's length
        self.v_junction = 0.0  # the most this block may enter at
        self.v_back = 0.0  # the most it may enter at and still stop by the window's end


def trapezoid_time_s(length_mm: float, v_entry: float, v_exit: float, v_cruise: float, accel: float) -> float:
    """Time of one move: accelerate from v_entry, cruise, decelerate to v_exit (mm, mm/s)."""
    if length_mm <= 0:
        return 0.0
    v_entry, v_exit = min(v_entry, v_cruise), min(v_exit, v_cruise)
    d_acc = (v_cruise * v_cruise - v_entry * v_entry) / (2 * accel)
    d_dec = (v_cruise * v_cruise - v_exit * v_exit) / (2 * accel)
    if d_acc + d_dec <= length_mm:
        return (v_cruise - v_entry) / accel + (v_cruise - v_exit) / accel + (length_mm - d_acc - d_dec) / v_cruise
    # Never reaches cruise: a triangle peaking where the two ramps meet.
    v_peak = math.sqrt(max((2 * accel * length_mm + v_entry * v_entry + v_exit * v_exit) / 2, 0.0))
    v_peak = max(v_peak, v_entry, v_exit)
    return (v_peak - v_entry) / accel + (v_peak - v_exit) / accel


class ScalarPlanner:
    """The estimator's planner as it was: one move at a time in plain Python, its own backward
    pass and executions (the reference the array planner must equal, bit for bit)."""

    def __init__(self, limits, window: int = 16):
        self.limits = limits
        self.window = max(1, int(window))
        self.queue: deque[_Block] = deque()
        self.time_s = 0.0
        self.executed = 0  # blocks executed so far
        self.added = 0
        # Exit speed of the last executed block; inf after a stop, so that a block may start at
        # its own junction speed (0 with junction deviation, the jerk-safe speed with jerk).
        self.v_exec_exit = math.inf
        self.prev: _Block | None = None  # last block added (for the junction)
        self.prev_safe = 0.0
        self.pending: deque[tuple[int, int]] = deque()  # (line index, blocks added before it)
        self.checkpoints: list[tuple[int, float]] = []

    def mark(self, line_index: int) -> None:
        """Record the time at which every move added so far has run (resolved on execution)."""
        if self.executed >= self.added:
            self.checkpoints.append((line_index, self.time_s))
        else:
            self.pending.append((line_index, self.added))

    # -- adding -------------------------------------------------------------------
    def add(self, dx: float, dy: float, dz: float, de: float, feed_mm_s: float) -> None:
        """Queue a move by its axis deltas (mm) at a feedrate (mm/s). Unrolled: this is the hot loop."""
        lim = self.limits
        xyz2 = dx * dx + dy * dy + dz * dz
        if xyz2 > 1e-18:
            length = math.sqrt(xyz2)
            accel = lim.print_accel if de > 1e-12 else lim.travel_accel
        elif de > 1e-9 or de < -1e-9:
            length = abs(de)
            accel = lim.retract_accel
        else:
            return
        inv = 1.0 / length
        ux, uy, uz, ue = dx * inv, dy * inv, dz * inv, de * inv
        v_nom = feed_mm_s * lim.feed_percent * 0.01
        mf, ma = lim.max_feed, lim.max_accel
        if ux:
            au = ux if ux > 0 else -ux
            if v_nom * au > mf["X"]:
                v_nom = mf["X"] / au
            if accel * au > ma["X"]:
                accel = ma["X"] / au
        if uy:
            au = uy if uy > 0 else -uy
            if v_nom * au > mf["Y"]:
                v_nom = mf["Y"] / au
            if accel * au > ma["Y"]:
                accel = ma["Y"] / au
        if uz:
            au = uz if uz > 0 else -uz
            if v_nom * au > mf["Z"]:
                v_nom = mf["Z"] / au
            if accel * au > ma["Z"]:
                accel = ma["Z"] / au
        if ue:
            au = ue if ue > 0 else -ue
            if v_nom * au > mf["E"]:
                v_nom = mf["E"] / au
            if accel * au > ma["E"]:
                accel = ma["E"] / au
        block = _Block(length, accel, v_nom if v_nom > _MIN_PLANNER_SPEED else _MIN_PLANNER_SPEED,
                       (ux, uy, uz, ue))
        block.v_junction = self._junction(block)
        self._push(block)

    def _junction(self, block: _Block) -> float:
        prev = self.prev
        if self.limits.junction_dev is None:
            return self._jerk_junction(block)
        if prev is None:
            return 0.0
        px, py, pz, pe = prev.unit
        bx, by, bz, be = block.unit
        norm2 = (px * px + py * py + pz * pz + pe * pe) * (bx * bx + by * by + bz * bz + be * be)
        cos_theta = -(px * bx + py * by + pz * bz + pe * be) / math.sqrt(norm2)  # Marlin's junction_cos_theta
        v_max = prev.v_nom if prev.v_nom < block.v_nom else block.v_nom
        if cos_theta > 0.999999:  # a full reversal: stop
            return _MIN_PLANNER_SPEED
        if cos_theta < -0.999999:  # straight on
            return v_max
        sin_half = math.sqrt(0.5 * (1.0 - cos_theta))
        v2 = block.accel * self.limits.junction_dev * sin_half / (1.0 - sin_half)
        # Marlin 2.0.9+: a short segment at a gentle turn is part of an arc; cap by its radius.
        if block.length < 1.0 and cos_theta < -0.7071:
            deflection = math.pi - math.acos(cos_theta)
            v2 = min(v2, block.length / max(deflection, 1e-9) * block.accel)
        v = math.sqrt(v2)
        if v > v_max:
            v = v_max
        return v if v > _MIN_PLANNER_SPEED else _MIN_PLANNER_SPEED

    def _jerk_junction(self, block: _Block) -> float:
        """Classic jerk (Marlin without junction deviation): per-axis speed steps <= jerk."""
        jerk = self.limits.jerk
        speeds = [u * block.v_nom for u in block.unit]
        safe = block.v_nom
        for axis, v in zip("XYZE", speeds):
            if abs(v) > jerk[axis]:
                safe = min(safe, block.v_nom * jerk[axis] / abs(v))
        prev = self.prev
        if prev is None:
            self.prev_safe = safe
            return safe
        v_junction = min(prev.v_nom, block.v_nom)
        factor = 1.0
        for i, axis in enumerate("XYZE"):
            v_exit = prev.unit[i] * v_junction
            v_entry = block.unit[i] * v_junction
            step = abs(v_exit - v_entry) if v_exit * v_entry >= 0 else max(abs(v_exit), abs(v_entry))
            if step * factor > jerk[axis]:
                factor = jerk[axis] / step
        v_junction *= factor
        if self.prev_safe > v_junction * 0.99 and safe > v_junction * 0.99:
            v_junction = safe
        self.prev_safe = safe
        return v_junction

    def _push(self, block: _Block) -> None:
        queue = self.queue
        queue.append(block)
        self.prev = block
        self.added += 1
        # Backward pass: the newest block must be able to stop; walk back until nothing changes.
        v_next2 = 0.0
        for b in reversed(queue):
            v_back = math.sqrt(v_next2 + 2.0 * b.accel * b.length)
            if v_back > b.v_junction:
                v_back = b.v_junction
            if v_back == b.v_back and b is not block:
                break
            b.v_back = v_back
            v_next2 = v_back * v_back
        if len(queue) > self.window:
            self._execute_one()

    # -- executing ------------------------------------------------------------------
    def _execute_one(self) -> None:
        b = self.queue.popleft()
        v_entry = self.v_exec_exit if self.v_exec_exit < b.v_back else b.v_back
        v_exit = self.queue[0].v_back if self.queue else 0.0
        reach = math.sqrt(v_entry * v_entry + 2.0 * b.accel * b.length)
        if reach < v_exit:
            v_exit = reach
        if b.v_nom < v_exit:
            v_exit = b.v_nom
        self.time_s += trapezoid_time_s(b.length, v_entry, v_exit, b.v_nom, b.accel)
        self.v_exec_exit = v_exit
        self.executed += 1
        while self.pending and self.pending[0][1] <= self.executed:
            self.checkpoints.append((self.pending.popleft()[0], self.time_s))

    def flush(self) -> None:
        """Run everything queued and come to a stop (dwell, M400, heating, end of file)."""
        while self.queue:
            self._execute_one()
        self.v_exec_exit = math.inf
        self.prev = None
        self.prev_safe = 0.0


def scalar(limits, window, moves, marks, pre=()):
    planner = ScalarPlanner(limits, window)
    for m in pre:
        planner.add(*m)
    marks = sorted(marks, key=lambda m: m[1])
    j = 0
    for p, row in enumerate(zip(*(a.tolist() for a in moves))):
        while j < len(marks) and marks[j][1] <= p:
            planner.mark(marks[j][0])
            j += 1
        planner.add(*row)
    for line, _ in marks[j:]:
        planner.mark(line)
    return planner


def batched(limits, window, moves, marks, pre, rng):
    """The array planner fed in random batches (one move, a few, many) with the marks split among them."""
    planner = Planner(limits, window)
    for m in pre:
        planner.add(*m)
    n = len(moves[0])
    cuts = np.unique(np.concatenate([[0, n], rng.integers(0, n + 1, 12), rng.integers(0, min(n, 40) + 1, 6)]))
    for a, b in zip(cuts[:-1], cuts[1:]):
        last = b == n
        mine = [(line, p - a) for line, p in marks if a <= p < b or (last and p == b)]
        planner.add(*(m[a:b] for m in moves), marks=mine)
    return planner


def jerk_profile(profile):
    jerk = profile.motion.max_feedrate_mm_s.model_copy(update={"x": 10, "y": 10, "z": 0.4, "e": 5})
    return profile.model_copy(update={"motion": profile.motion.model_copy(
        update={"junction_deviation_mm": None, "jerk_mm_s": jerk})})


@pytest.mark.parametrize("jerk", [False, True])
@pytest.mark.parametrize("seed,window,n,pre", [(0, 16, 3000, 0), (1, 16, 2000, 5), (2, 4, 500, 30),
                                                (3, 1, 300, 2), (4, 32, 1500, 0)])
def test_the_planner_equals_the_one_move_reference_bit_for_bit(profile, seed, window, n, pre, jerk):
    prof = jerk_profile(profile) if jerk else profile
    rng = np.random.default_rng(seed)
    moves = raster_moves(rng, n)
    before = [tuple(float(a[i]) for a in raster_moves(rng, pre)) for i in range(pre)]
    marks = [(10_000 + i, int(p)) for i, p in enumerate(sorted(rng.integers(0, n + 1, 40)))]
    ref = scalar(MotionLimits.from_profile(prof), window, moves, marks, before)
    vec = batched(MotionLimits.from_profile(prof), window, moves, marks, before, rng)
    assert (vec.time_s, vec.executed, vec.added) == (ref.time_s, ref.executed, ref.added)
    # Then more moves, a stop in the middle, and a stop at the end.
    tail = raster_moves(rng, 80)
    for p in (vec, ref):
        for i, row in enumerate(zip(*(a.tolist() for a in tail))):
            if i == 40:
                p.flush()
            p.add(*row)
        p.flush()
    assert vec.time_s == ref.time_s and vec.time_s > 0 and math.isfinite(vec.time_s)
    assert sorted(vec.checkpoints) == sorted(ref.checkpoints) and len(ref.checkpoints) == 40


def test_one_long_move_is_its_closed_form(profile):
    lim = MotionLimits.from_profile(profile)
    planner = Planner(lim, 16)
    planner.add(400.0, 0.0, 0.0, 0.0, 150.0)
    planner.flush()
    assert planner.time_s == pytest.approx(400 / 150 + 150 / lim.travel_accel)
    assert planner.time_s == planner_trapezoid_s(400.0, 0.0, 0.0, 150.0, lim.travel_accel)


def test_text_in_any_batch_size_gives_the_same_estimate(profile, monkeypatch):
    """The batches (planner runs, reader pushes, file chunks) never change a number."""
    from fourdmesh.fabrication import planner, tokens

    rng = np.random.default_rng(11)
    dx, dy, dz, de, feed = raster_moves(rng, 3000)
    x, y = 100 + np.cumsum(dx) % 200, 100 + np.cumsum(dy) % 200
    lines = ["G90", "M83", "G92 E0"]
    for i in range(3000):
        lines.append(f"G1 X{x[i]:.3f} Y{y[i]:.3f} E{de[i]:.5f} F{feed[i] * 60:.0f}")
        if i % 700 == 0:
            lines += [";LAYER_CHANGE", "M204 P900 T1500", "G4 P50", "M106 S200", "G92 E0"]
    whole = estimate_lines(lines, profile, checkpoint_every=97)
    monkeypatch.setattr(planner, "_BATCH", 7)
    monkeypatch.setattr(tokens, "CHUNK_LINES", 101)
    small = estimate_lines(lines, profile, checkpoint_every=97)
    assert (small.time_s, small.filament_mm, small.checkpoints, small.moves, small.layers) == \
        (whole.time_s, whole.filament_mm, whole.checkpoints, whole.moves, whole.layers)


def test_numeric_moves_in_any_slice_size_equal_the_text(profile, monkeypatch):
    from fourdmesh.fabrication import estimate
    from fourdmesh.fabrication.estimate import EstimateStream
    from fourdmesh.fabrication.tokens import parse_line

    rng = np.random.default_rng(12)
    body = []
    for i in range(900):
        if i % 150 == 0:
            body += [";LAYER_CHANGE", f";LAYER:{i // 150}"]
        body.append(f"G1 X{rng.uniform(10, 400):.3f} Y{rng.uniform(10, 250):.3f} E{rng.uniform(0, 1):.5f}"
                    + (f" F{rng.integers(600, 9000)}" if i % 7 == 0 else ""))
    head, tail = ["G90", "M83", "G92 E0"], ["M400", "G4 P10"]
    idx = [i for i, l in enumerate(body) if l.startswith("G1")]
    cols = [np.array([parse_line(body[i]).params.get(c, np.nan) for i in idx]) for c in "XYZEF"]
    change = [i for i, l in enumerate(body) if l.startswith(";LAYER_CHANGE")]
    colon = [i for i, l in enumerate(body) if l.startswith(";LAYER:")]

    def numeric():
        stream = EstimateStream(profile, checkpoint_every=50)
        stream.lines(head)
        stream.moves(len(body), idx, *cols, layer_change=change, layer_colon=colon)
        stream.lines(tail)
        return stream.finish()

    text = estimate_lines(head + body + tail, profile, checkpoint_every=50)
    whole = numeric()
    monkeypatch.setattr(estimate, "CHUNK_LINES", 7)
    sliced = numeric()
    for est in (whole, sliced):
        assert (est.time_s, est.filament_mm, est.checkpoints, est.layers) == \
            (text.time_s, text.filament_mm, text.checkpoints, text.layers)
