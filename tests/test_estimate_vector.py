"""Planner.add_many (numpy) against Planner.add (one move at a time): the same numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fourdmesh.estimate import Planner, _Limits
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


def scalar(limits, window, moves, marks, pre=()):
    planner = Planner(limits, window)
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


@pytest.mark.parametrize("seed,window,n,pre", [(0, 16, 3000, 0), (1, 16, 2000, 5), (2, 4, 500, 30),
                                                (3, 1, 300, 2), (4, 32, 1500, 0)])
def test_add_many_is_add_one_by_one_bit_for_bit(profile, seed, window, n, pre):
    rng = np.random.default_rng(seed)
    moves = raster_moves(rng, n)
    before = [tuple(float(a[i]) for a in raster_moves(rng, pre)) for i in range(pre)]
    marks = [(10_000 + i, int(p)) for i, p in enumerate(sorted(rng.integers(0, n + 1, 40)))]
    ref = scalar(_Limits.from_profile(profile), window, moves, marks, before)
    vec = Planner(_Limits.from_profile(profile), window)
    for m in before:
        vec.add(*m)
    vec.add_many(*moves, marks=marks)
    assert (vec.time_s, vec.executed, vec.added) == (ref.time_s, ref.executed, ref.added)
    assert [(b.length, b.v_junction, b.v_back, b.v_nom) for b in vec.queue] == \
        [(b.length, b.v_junction, b.v_back, b.v_nom) for b in ref.queue]
    assert vec.v_exec_exit == ref.v_exec_exit and vec.prev.unit == ref.prev.unit
    # Then the same text-side moves after the batch, and a stop.
    tail = raster_moves(rng, 50)
    for p in (vec, ref):
        for row in zip(*(a.tolist() for a in tail)):
            p.add(*row)
        p.flush()
    assert vec.time_s == ref.time_s and vec.time_s > 0
    assert sorted(vec.checkpoints) == sorted(ref.checkpoints) and len(ref.checkpoints) == 40


def test_add_many_with_classic_jerk_takes_the_scalar_path(profile):
    jerk = profile.motion.max_feedrate_mm_s.model_copy(update={"x": 10, "y": 10, "z": 0.4, "e": 5})
    prof = profile.model_copy(update={"motion": profile.motion.model_copy(
        update={"junction_deviation_mm": None, "jerk_mm_s": jerk})})
    moves = raster_moves(np.random.default_rng(7), 400)
    ref = scalar(_Limits.from_profile(prof), 16, moves, [])
    vec = Planner(_Limits.from_profile(prof), 16)
    vec.add_many(*moves)
    ref.flush()
    vec.flush()
    assert vec.time_s == ref.time_s and math.isfinite(vec.time_s)
