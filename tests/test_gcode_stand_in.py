"""gcode._check_safe_moves: the body judged by its moves' extremes (NaN = no word) must refuse
exactly the bodies whose text the full safety scan refuses, wherever the bad number sits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fourdmesh.errors import GcodeError
from fourdmesh.fabrication import gcode
from fourdmesh.fabrication.safety import limits_from_profile, scan_safety
from fourdmesh.profile import load_profile


@pytest.fixture(scope="module")
def profile():
    return load_profile("stacker_s4")


def _body(rng, n):
    """Moves inside the volume, a random third of each axis's words left out."""
    vol = limits_from_profile(load_profile("stacker_s4"))
    cols = []
    for lo, hi in ((0.0, vol.x_mm), (0.0, vol.y_mm), (0.0, min(vol.z_mm, 5.0))):
        c = np.round(rng.uniform(lo + 1, hi - 1, n), 3)
        c[rng.random(n) < 0.33] = np.nan
        cols.append(c)
    return cols


def _text(cols):
    lines = []
    for x, y, z in zip(*cols):
        words = [f"{a}{v!r}" for a, v in zip("XYZ", (x, y, z)) if not math.isnan(v)]
        lines.append("G1 " + " ".join(words) if words else "G4 P0")
    return lines


def _check(cols, profile):
    n = len(cols[0])
    moves = (np.arange(n), *cols, np.full(n, np.nan), np.full(n, 1800.0))
    text = _text(cols)
    gcode._check_safe_moves(["G90", "M83"], moves, [], ["G90", "M83"] + text, profile, "t")


@pytest.mark.parametrize("seed", range(4))
def test_stand_in_refuses_what_the_scan_refuses(profile, seed):
    rng = np.random.default_rng(seed)
    limits = limits_from_profile(profile)
    cols = _body(rng, 800)
    _check(cols, profile)  # all inside: accepted
    for axis, bad in ((0, 9999.0), (1, -50.0), (2, math.inf), (0, -math.inf), (2, 999.0)):
        broken = [c.copy() for c in cols]
        at = int(rng.integers(0, 800)) if seed % 2 else 799  # the last word too
        broken[axis][at] = bad
        assert next(iter(scan_safety(["G90"] + _text(broken), limits, max_violations=1)), None)
        with pytest.raises(GcodeError):
            _check(broken, profile)


def test_last_word_is_the_last_number_given():
    a = np.full(10000, np.nan)
    assert math.isnan(gcode._last(a))
    a[17] = 3.5
    assert gcode._last(a) == 3.5
    a[9000] = -1.25
    assert gcode._last(a) == -1.25
