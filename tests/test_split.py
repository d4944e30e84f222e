"""split: cutting a mesh along its edges into disk pieces that fit."""

import math

import numpy as np
import pytest

from fourdmesh.mesh import samples
from fourdmesh.errors import UserError
from fourdmesh.pieces.split import face_edges, fits_rectangle, is_disk, parse_size, partition


def _check_partition(surface, part, n):
    f = surface.faces
    assert part.n_pieces == n
    assert sorted(np.unique(part.labels)) == list(range(n))
    for p in range(n):
        assert is_disk(f[part.labels == p]), f"piece {p} is not a disk"
    # The cut edges are exactly the edges whose two faces lie in different pieces.
    edges, side = face_edges(f)
    owners = [set() for _ in edges]
    for face, row in enumerate(side):
        for e in row:
            owners[e].add(int(part.labels[face]))
    on_cut = {tuple(edges[e]) for e in range(len(edges)) if len(owners[e]) == 2}
    assert on_cut == {tuple(sorted(map(int, e))) for e in part.cut_edges}
    v = surface.vertices
    assert part.cut_length_mm == pytest.approx(sum(np.linalg.norm(v[b] - v[a]) for a, b in on_cut))


@pytest.mark.parametrize("make", [lambda: samples.saddle(n=14), lambda: samples.spherical_cap(n=8),
                                  lambda: samples.dome(n=9), lambda: samples.cylinder_patch(n=12)])
@pytest.mark.parametrize("n", [2, 3])
def test_forced_counts_give_disk_pieces_of_similar_area(make, n):
    s = make()
    part = partition(s.vertices, s.faces, pieces=n)
    _check_partition(s, part, n)
    a = np.linalg.norm(np.cross(s.vertices[s.faces[:, 1]] - s.vertices[s.faces[:, 0]],
                                s.vertices[s.faces[:, 2]] - s.vertices[s.faces[:, 0]]), axis=1)
    share = np.bincount(part.labels, weights=a) / a.sum()
    assert share.min() > 0.45 / n and share.max() < 1.8 / n


def test_a_square_in_two_is_cut_about_straight_across():
    s = samples.plane(size_mm=100.0, n=12)
    part = partition(s.vertices, s.faces, pieces=2)
    # The shortest cut of a square into halves is a straight line of 100 mm; allow a ragged staircase.
    assert 100.0 - 1e-6 <= part.cut_length_mm <= 100.0 * math.sqrt(2) + 1e-6


def test_fewest_pieces_that_fit():
    s = samples.plane(size_mm=100.0, n=12)
    part = partition(s.vertices, s.faces, fits=lambda idx: fits_rectangle(
        s.vertices[np.unique(s.faces[idx])][:, :2], 110.0, 55.0))
    assert part.n_pieces == 2  # 100 x 100 does not fit 110 x 55; its halves do
    _check_partition(s, part, 2)
    with pytest.raises(UserError, match="at most 3 pieces"):
        partition(s.vertices, s.faces, fits=lambda idx: False, max_pieces=3)


def _sweep_fits(pts, W, H, m):
    a = np.radians(np.arange(0, 180, 0.02))
    x = pts @ np.array([np.cos(a), np.sin(a)])
    y = pts @ np.array([-np.sin(a), np.cos(a)])
    return bool(((np.ptp(x, axis=0) + 2 * m <= W) & (np.ptp(y, axis=0) + 2 * m <= H)).any())


def test_fits_rectangle_agrees_with_a_fine_rotation_sweep():
    rng = np.random.default_rng(4)
    for trial in range(40):
        pts = rng.normal(size=(12, 2)) * rng.uniform(5, 60, size=2) + rng.uniform(-50, 50, size=2)
        W, H, m = rng.uniform(20, 150), rng.uniform(20, 150), rng.uniform(0, 5)
        got = fits_rectangle(pts, W, H, m)
        # Independent answer: every rotation in 0.02 degree steps, with half a mm either way.
        if _sweep_fits(pts, W - 0.5, H - 0.5, m):
            assert got, (trial, W, H)
        if got:
            assert _sweep_fits(pts, W + 0.5, H + 0.5, m), (trial, W, H)


def test_is_disk_refuses_pinches_rings_and_two_parts():
    s = samples.plane(size_mm=100.0, n=4)  # 4 x 4 cells, 32 triangles
    f = s.faces
    assert is_disk(f)
    centre_cells = [i for i, t in enumerate(f) if all(0.25 < s.vertices[v, 0] / 100 + 0.5 < 0.75
                                                      and 0.25 < s.vertices[v, 1] / 100 + 0.5 < 0.75 for v in t)]
    assert not is_disk(np.delete(f, centre_cells, axis=0)) or not centre_cells
    assert not is_disk(f[[0, len(f) - 1]])  # two faces far apart


@pytest.mark.parametrize("text", ["300", "axb", "0x10", "10x-5", "nanx4", "1x2x3"])
def test_parse_size_refuses_bad_sizes(text):
    with pytest.raises(UserError, match="--max-piece"):
        parse_size(text)


def test_parse_size():
    assert parse_size("300x200") == (300.0, 200.0)
    assert parse_size("120.5X80") == (120.5, 80.0)
