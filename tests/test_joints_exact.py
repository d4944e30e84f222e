"""joints.clip_convex and polygon_area in Python floats: the same numbers, bit for bit, as the
numpy formulas they replaced (the design's G-code must not change), on varied convex polygons."""

from __future__ import annotations

import math

import numpy as np

from fourdmesh.pattern import joints


def _area_numpy(poly):
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _clip_numpy(poly, nx, ny, c):
    """Sutherland-Hodgman with numpy's norm for the near-duplicate vertices (the former code)."""
    d = poly @ np.array([nx, ny]) - c
    inside = d <= 1e-12
    if inside.all():
        return poly
    if not inside.any():
        return np.zeros((0, 2))
    out, n = [], len(poly)
    for i in range(n):
        j = (i + 1) % n
        if inside[i]:
            out.append(poly[i].tolist())
        if inside[i] != inside[j]:
            s = float(d[i]) / (float(d[i]) - float(d[j]))
            (xi, yi), (xj, yj) = poly[i].tolist(), poly[j].tolist()
            out.append([xi + s * (xj - xi), yi + s * (yj - yi)])
    out = np.array(out)
    keep = np.linalg.norm(out - np.roll(out, 1, axis=0), axis=1) > 1e-10
    return out[keep] if keep.sum() >= 3 else np.zeros((0, 2))


def _polygons(rng, count):
    for t in range(count):
        n = int(rng.integers(3, 12))  # both sides of numpy's 8-term pairwise sum
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        r = rng.uniform(0.05, 60)
        poly = np.column_stack([np.cos(ang), np.sin(ang)]) * r + rng.normal(size=2) * 100
        if t % 3 == 0:  # rounded corners repeat numbers and make exact ties
            poly = np.round(poly, int(rng.integers(0, 4)))
        yield t, poly, r


def test_polygon_area_bit_for_bit():
    rng = np.random.default_rng(7)
    for _, poly, _ in _polygons(rng, 20000):
        want, got = _area_numpy(poly), joints.polygon_area(poly)
        assert got == want and math.copysign(1, got) == math.copysign(1, want), (poly, want, got)
    assert joints.polygon_area(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 3.0], [0.0, 3.0]])) == 6.0


def test_clip_convex_bit_for_bit():
    rng = np.random.default_rng(11)
    cut = 0
    for t, poly, r in _polygons(rng, 20000):
        th = rng.uniform(0, 2 * np.pi)
        nx, ny = (1.0, 0.0) if t % 5 == 0 else (math.cos(th), math.sin(th))
        d = poly @ np.array([nx, ny])
        c = float(d[0]) if t % 7 == 0 else float(d.mean() + rng.normal() * r * 0.3)  # through a corner too
        want, got = _clip_numpy(poly, nx, ny, c), joints.clip_convex(poly, nx, ny, c)
        assert got.shape == want.shape and np.array_equal(got, want), (poly, nx, ny, c)
        cut += 0 < len(got) < len(poly) + 1 and not np.array_equal(got, poly)
    assert cut > 5000  # most of them were really cut
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert np.array_equal(joints.clip_convex(square, 1.0, 0.0, 0.5), [[0, 0], [0.5, 0], [0.5, 1], [0, 1]])
