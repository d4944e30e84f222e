"""Bending method, stage 5: the same net on the plane, by the compass method with each edge's
own length (the flat edges have exactly the arc lengths)."""

from __future__ import annotations

import math

import numpy as np

from .net import anti_diagonal
from .query import row_dot


def flat_net(length_i: np.ndarray, length_j: np.ndarray, centre_index: tuple[int, int],
             seed_angle_rad: float = 0.5 * np.pi) -> tuple[np.ndarray, np.ndarray]:
    """Lay the net out on the plane by the compass method with variable edge lengths.

    ``length_i[i, j]`` is the length of the i-edge (i, j)-(i+1, j), ``length_j[i, j]`` of the
    j-edge (i, j)-(i, j+1), NaN where there is no edge. The seeds become straight lines (a
    geodesic's beams bend only out of the plane) at ``seed_angle_rad`` to each other; node
    (i, j) is where circles of its two inner edges' lengths around its two inner
    neighbours meet, on the side away from the diagonal neighbour.
    Returns (xy (n_i, n_j, 2) NaN where unplaced, placed mask).
    """
    n_i, n_j = length_i.shape[0] + 1, length_j.shape[1] + 1
    ci, cj = centre_index
    xy = np.full((n_i, n_j, 2), np.nan)
    xy[ci, cj] = 0.0
    dir_i = np.array([1.0, 0.0])
    dir_j = np.array([math.cos(seed_angle_rad), math.sin(seed_angle_rad)])
    _seed_line(xy[ci:, cj], length_i[ci:, cj], dir_i)
    _seed_line(xy[ci::-1, cj], length_i[ci - 1::-1, cj] if ci > 0 else length_i[:0, cj], -dir_i)
    _seed_line(xy[ci, cj:], length_j[ci, cj:], dir_j)
    _seed_line(xy[ci, cj::-1], length_j[ci, cj - 1::-1] if cj > 0 else length_j[ci, :0], -dir_j)
    for k in range(2, n_i + n_j):
        I, J, IA, JA, IB, JB, ID, JD = anti_diagonal(k, ci, cj, n_i, n_j)
        la = length_i[np.minimum(I, IA), J]
        lb = length_j[I, np.minimum(J, JB)]
        x, ok = circle_circle(xy[IA, JA], xy[IB, JB], la, lb, xy[ID, JD])
        if not np.isfinite(xy[IA, JA, 0]).any():
            break
        xy[I[ok], J[ok]] = x[ok]
    return xy, np.isfinite(xy[..., 0])


def _seed_line(out: np.ndarray, lengths: np.ndarray, direction: np.ndarray) -> None:
    """Fill ``out[1:]`` along ``direction`` from ``out[0]`` by the cumulative lengths (in place)."""
    run = np.cumsum(lengths[: len(out) - 1])
    out[1: 1 + len(run)] = out[0] + run[:, None] * direction


def circle_circle(A: np.ndarray, B: np.ndarray, ra: np.ndarray, rb: np.ndarray,
                  D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intersections of circles (A, ra) and (B, rb) on the side of line AB away from D.
    ok is False where the circles do not meet (or an input is missing)."""
    ab = B - A
    d = np.hypot(ab[:, 0], ab[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        u = ab / d[:, None]
        x = (ra**2 - rb**2 + d**2) / (2 * d)
        h = np.sqrt(ra**2 - x**2)
    perp = np.column_stack([-u[:, 1], u[:, 0]])
    side_d = row_dot(D - A, perp)
    sign = np.where(side_d > 0, -1.0, 1.0)
    p = A + x[:, None] * u + (sign * h)[:, None] * perp
    ok = np.isfinite(p).all(axis=1) & (d > 0)
    return p, ok


def grid_lengths(shape: tuple[int, int], edges: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scatter per-edge lengths (edges as flat grid ids) into the (length_i, length_j) arrays."""
    n_i, n_j = shape
    li = np.full((n_i - 1, n_j), np.nan)
    lj = np.full((n_i, n_j - 1), np.nan)
    a, b = np.minimum(edges[:, 0], edges[:, 1]), np.maximum(edges[:, 0], edges[:, 1])
    is_i = (b - a) == n_j
    li[a[is_i] // n_j, a[is_i] % n_j] = length[is_i]
    lj[a[~is_i] // n_j, a[~is_i] % n_j] = length[~is_i]
    return li, lj
